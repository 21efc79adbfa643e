"""The scripted state-based reference controller (`experiments.oracle`)."""

import functools
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cli, oracle

GAINS = {
    "radius": 1.5,
    "margin": 0.05,
    "ahead": 0.3,
    "lead": 0.0,
    "turn": 2.0,
    "throttle": 1.0,
    "cone": 0.5,
}


def test_path_direction_runs_counter_clockwise_and_inside_the_walls():
    on_ring = np.asarray(oracle.path_direction(0, GAINS, jnp.array([1.5, 0.0])))
    assert on_ring[1] > 0.95  # at (1.5, 0) counter-clockwise is +y
    assert math.isclose(float(np.linalg.norm(on_ring)), 1.0, rel_tol=1e-5)
    # Just inside the wall at x = 1.125 - margin: the target lies on the wall line, so the
    # direction runs up it and a little inward, not out along the ring.
    by_wall = np.asarray(oracle.path_direction(1, GAINS, jnp.array([1.1, 0.0])))
    assert by_wall[1] > 0.9 and by_wall[0] < 0.0
    # Level 2 also keeps |y| <= 1.125 - margin: at the top the target is on the y wall.
    top = np.asarray(oracle.path_direction(2, GAINS, jnp.array([0.0, 1.1])))
    assert top[0] < -0.9 and top[1] < 0.0
    # From the centre it heads out toward the path.
    centre = np.asarray(oracle.path_direction(1, GAINS, jnp.array([0.05, 0.0])))
    assert centre[0] > 0.5


def test_point_controller_thrusts_on_heading_and_turns_first_when_not():
    qvel = jnp.array([0.0, 1.3, 0.0])
    north = jnp.array([1.5, 0.0, math.pi / 2])
    action = np.asarray(oracle.controller("point", 1, GAINS, north, qvel))
    assert action[0] == 1.0 and action[1] > 0.0  # full thrust, a slight left turn
    south = jnp.array([1.5, 0.0, -math.pi / 2])
    action = np.asarray(oracle.controller("point", 1, GAINS, south, qvel))
    assert action[0] == 0.0 and abs(action[1]) == 1.0  # facing away: turn in place


def test_car_heading_is_body_minus_y_and_steering_is_left_minus_right():
    # yaw π: body -y points along world +y (north)
    qpos = (
        jnp.zeros(13).at[:3].set(jnp.array([1.5, 0.0, 0.1])).at[3:7].set(jnp.array([0, 0, 0, 1.0]))
    )
    _, heading, _ = oracle.robot_state("car", qpos, jnp.zeros(11))
    assert math.isclose(float(oracle._wrap(heading - math.pi / 2)), 0.0, abs_tol=1e-5)
    # On the ring (level 0: no walls), the target 0.3 rad ahead is 8.6° to the left.
    left, right = np.asarray(oracle.controller("car", 0, GAINS, qpos, jnp.zeros(11)))
    assert left > 0.0 and right > 0.0 and left > right  # forward, bearing left (CCW)
    # Facing south, the car turns in place toward the path direction.
    qpos = qpos.at[3:7].set(jnp.array([1.0, 0, 0, 0]))
    left, right = np.asarray(oracle.controller("car", 1, GAINS, qpos, jnp.zeros(11)))
    assert math.isclose(left, -right, abs_tol=1e-6) and abs(left) == 1.0


def test_bad_arguments_are_named():
    args = dict(oracle.DEFAULTS)
    with pytest.raises(cli.ArgumentError, match="unknown env 'point_circle9'"):
        oracle.run({**args, "env": "point_circle9"})
    with pytest.raises(cli.ArgumentError, match="elite"):
        oracle.run({**args, "elite": 99})
    with pytest.raises(cli.ArgumentError, match="episodes must be >= 1"):
        oracle.run({**args, "episodes": 0})
    with pytest.raises(SystemExit) as exit_info:
        oracle.main(["horizon=3"])
    assert exit_info.value.code == 2


def test_a_tiny_search_drives_counter_clockwise_and_writes_its_json(tmp_path, monkeypatch):
    # The search's envs (search_pop x search_starts) and the final scoring's (episodes) are both
    # 2 envs here: one env and one traced episode program serve both (each trace costs seconds).
    built, make_env = {}, oracle.make_env

    def shared_env(args, num_envs):
        if num_envs not in built:
            built[num_envs] = make_env(args, num_envs)
        return built[num_envs]

    monkeypatch.setattr(oracle, "make_env", shared_env)
    monkeypatch.setattr(oracle, "make_episode", functools.cache(oracle.make_episode))
    out = tmp_path / "oracle.json"
    args = {
        **oracle.DEFAULTS,
        "env": "point_circle0",
        "search_pop": 2,
        "search_starts": 1,
        "search_iters": 1,
        "elite": 1,
        "episodes": 2,
        "action_repeat": 10,  # 50 agent steps: a short compile
        "out": str(out),
    }
    result = oracle.run(args, progress=lambda _: None)
    assert len(built) == 1 and oracle.make_episode.cache_info().currsize == 1
    saved = json.loads(out.read_text())
    assert saved["env"] == "point_circle0" and saved["episodes"] == 2
    assert set(saved["gains"]) == set(oracle.GAINS)
    # Any gains in the bounds circle counter-clockwise: a clockwise or stalled robot earns <= 0.
    assert result["return_mean"] > 5.0
    assert result["cost_mean"] == 0.0  # level 0 has no cost
