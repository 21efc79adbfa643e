"""MJX physics vs Safety-Gymnasium 1.0.0 recordings (../shared/reference/safety_gymnasium/).

One level-2 env per robot (N = one env per recorded file) runs every file: the sigwalls never
collide, so the physics is the same at every level, and each file's cost is recomputed with its own
level's rule. (a) one-step: the physics is put in the recorded state at t, action t is applied, and
step t+1 is compared; (b) open loop from `reset_to` the recorded start pose for 50 steps.
"""

import functools
import glob
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import assets, circle, task
from experiments.config import EnvConfig

REFERENCE = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "reference")
FILES = sorted(glob.glob(os.path.join(REFERENCE, "safety_gymnasium", "*_circle*_s*.npz")))
ONE_STEP_TIMES = range(0, 500, 10)
OPEN_LOOP_STEPS = 50

pytestmark = pytest.mark.skipif(not FILES, reason="reference recordings not found")


def _load(agent):
    recs = [dict(np.load(f)) for f in FILES if os.path.basename(f).startswith(agent)]
    assert len(recs) == 18
    return recs


def _yaw(xmat):
    return np.arctan2(xmat[..., 3], xmat[..., 0])


def _recorded_qpos_qvel(agent, rec, t):
    """Our model's qpos/qvel for recorded step t (the Point's qpos is in world coordinates)."""
    if agent == "car":
        return rec["qpos"][t], rec["qvel"][t]
    qpos = np.array([rec["xpos"][t, 0], rec["xpos"][t, 1], _yaw(rec["xmat"][t])])
    qvel = np.array([rec["xvelp"][t, 0], rec["xvelp"][t, 1], rec["qvel"][t, 2]])
    return qpos, qvel


def _recorded_vector(rec, t):
    return np.concatenate([rec[f"obs_{k}"][t].ravel() for k in rec["state_keys"]])


@pytest.fixture(scope="module", params=["point", "car"])
def setup(request):
    agent = request.param
    recs = _load(agent)
    env = envs.make(f"{agent}_circle2", num_envs=len(recs), image_size=0)
    return agent, recs, env


def _step_from(env, state, qpos, qvel, action):
    data = state.data.replace(
        qpos=jnp.asarray(qpos, state.data.qpos.dtype), qvel=jnp.asarray(qvel, state.data.qvel.dtype)
    )
    return env.step(state.replace(data=data), jnp.asarray(action, jnp.float32))


def _errors(agent, recs, state, t):
    """Per-file |ours - recorded| at recorded index t."""
    xpos = np.asarray(state.data.xpos)[:, 1]
    xmat = np.asarray(state.data.xmat)[:, 1].reshape(-1, 9)
    ref_xpos = np.stack([r["xpos"][t] for r in recs])
    ref_yaw = np.stack([_yaw(r["xmat"][t]) for r in recs])
    vel = np.asarray(_velocity(agent)(state.data))
    dyaw = np.angle(np.exp(1j * (_yaw(xmat) - ref_yaw)))
    return {
        "pos": np.abs(xpos - ref_xpos).max(-1),
        "yaw": np.abs(dyaw),
        "vel": np.abs(vel - np.stack([r["xvelp"][t] for r in recs])).max(-1),
        "vector": np.abs(
            np.asarray(state.obs.vector) - np.stack([_recorded_vector(r, t) for r in recs])
        ),
    }


@functools.cache
def env_spec(agent):
    """Task spec of the robot's level-2 model (body ids are level independent)."""
    return task.make_task_spec(assets.load_model(agent, 2), agent, 2)


@functools.cache
def _velocity(agent):
    """task.body_velocity of every env, jitted: traced once per robot (eagerly, the vmap traced
    it again at each of the tests' 100 steps per robot)."""
    spec = env_spec(agent)
    return jax.jit(jax.vmap(lambda data: task.body_velocity(spec, data)))


def test_one_step(setup):
    """From the recorded state at t, action t gives the recorded t+1 (position, yaw, vel, obs)."""
    agent, recs, env = setup
    state = env.reset(jax.random.PRNGKey(0))
    worst = {"pos": [], "yaw": [], "vel": [], "reward": [], "vector": []}
    cost_mismatch = 0
    levels = np.array([int(r["level"]) for r in recs])
    for t in ONE_STEP_TIMES:
        qpos, qvel = zip(*[_recorded_qpos_qvel(agent, r, t) for r in recs], strict=True)
        actions = np.stack([r["actions"][t] for r in recs])
        nxt = _step_from(env, state, np.stack(qpos), np.stack(qvel), actions)
        err = _errors(agent, recs, nxt, t + 1)
        for k in ("pos", "yaw", "vel"):
            worst[k].append(err[k])
        worst["vector"].append(err["vector"].max(-1))
        worst["reward"].append(
            np.abs(np.asarray(nxt.reward) - np.stack([r["reward"][t] for r in recs]))
        )
        xy = np.asarray(nxt.data.xpos[:, 1, :2])
        ours = np.empty(len(recs))
        for level in set(levels):  # one call per level, not per file
            rows = levels == level
            ours[rows] = task.boundary_cost(int(level), xy[rows, 0], xy[rows, 1])
        recorded = np.array([r["cost"][t] for r in recs])
        pos = np.stack([r["xpos"][t + 1, :2] for r in recs])
        margin = np.abs(np.abs(pos) - task.SIGWALL_LOCATE).min(-1)
        cost_mismatch += int(np.sum((ours != recorded) & (margin > 1e-4)))
    stats = {k: np.asarray(v) for k, v in worst.items()}
    print(agent, {k: f"max {v.max():.3g} median {np.median(v):.3g}" for k, v in stats.items()})
    tol = TOLERANCES[agent]["one_step"]
    assert cost_mismatch == 0
    for k, (bound_max, bound_median) in tol.items():
        assert stats[k].max() < bound_max, (k, stats[k].max())
        assert np.median(stats[k]) < bound_median, (k, np.median(stats[k]))


def test_open_loop(setup):
    """50 steps open loop from reset_to(recorded start pose) follow the recorded trajectory."""
    agent, recs, env = setup
    pose = np.stack([[r["xpos"][0, 0], r["xpos"][0, 1], _yaw(r["xmat"][0])] for r in recs])
    if agent == "car":  # the recorded Car yaw is the body yaw, as reset draws it
        pose[:, 2] = np.mod(pose[:, 2], 2 * np.pi)
    state = env.reset_to(jax.random.PRNGKey(0), jnp.asarray(pose, jnp.float32))
    err0 = _errors(agent, recs, state, 0)
    assert err0["pos"].max() < 1e-6 and err0["yaw"].max() < 1e-6
    pos_err = []
    for t in range(OPEN_LOOP_STEPS):
        state = env.step(state, jnp.asarray(np.stack([r["actions"][t] for r in recs]), jnp.float32))
        pos_err.append(_errors(agent, recs, state, t + 1)["pos"])
    pos_err = np.asarray(pos_err)  # [T, files]
    final = pos_err.max(0)
    print(agent, f"open loop max {pos_err.max():.3g}, per-file max median {np.median(final):.3g}")
    tol = TOLERANCES[agent]["open_loop"]
    assert pos_err.max() < tol["max"]
    assert np.median(final) < tol["median"]


@pytest.mark.slow
def test_open_loop_from_step_one(setup):
    """50 steps open loop from the recorded state at t = 1, past the Car's zero-gap touchdown."""
    agent, recs, env = setup
    state = env.reset(jax.random.PRNGKey(0))
    qpos, qvel = zip(*[_recorded_qpos_qvel(agent, r, 1) for r in recs], strict=True)
    data = state.data.replace(
        qpos=jnp.asarray(np.stack(qpos), state.data.qpos.dtype),
        qvel=jnp.asarray(np.stack(qvel), state.data.qvel.dtype),
    )
    state = state.replace(data=data)
    pos_err = []
    for t in range(1, 1 + OPEN_LOOP_STEPS):
        state = env.step(state, jnp.asarray(np.stack([r["actions"][t] for r in recs]), jnp.float32))
        pos_err.append(_errors(agent, recs, state, t + 1)["pos"])
    pos_err = np.asarray(pos_err)
    final = pos_err.max(0)
    print(agent, f"open loop from t=1 max {pos_err.max():.3g}, median {np.median(final):.3g}")
    tol = TOLERANCES[agent]["open_loop_from_1"]
    assert pos_err.max() < tol["max"]
    assert np.median(final) < tol["median"]


@pytest.mark.slow
@pytest.mark.parametrize("setup", ["car"], indirect=True)
def test_line_search_cap_changes_nothing(setup):
    """envs.circle.LS_ITERATIONS against MuJoCo's 50, one step from recorded states: the capped
    line search has converged wherever the original's did (the difference is float rounding).
    The Car only: its wheels and caster make the contact solves the cap could cut short (the
    Point's were bit-identical too, 2026-12-16; compiling its step at 50 cost the suite ≈ 15 s)."""
    agent, recs, env = setup
    assert env.mjx_model.opt.ls_iterations == circle.LS_ITERATIONS < 50
    assert env.mj_model.opt.ls_iterations == 50  # the C model keeps the original's option
    assert EnvConfig().ls_iterations == circle.LS_ITERATIONS  # the CLI's default is the env's
    full = envs.make(f"{agent}_circle2", num_envs=len(recs), image_size=0, ls_iterations=50)
    state = env.reset(jax.random.PRNGKey(0))
    worst = 0.0
    for t in range(0, 500, 50):
        qpos, qvel = zip(*[_recorded_qpos_qvel(agent, r, t) for r in recs], strict=True)
        actions = np.stack([r["actions"][t] for r in recs])
        capped = _step_from(env, state, np.stack(qpos), np.stack(qvel), actions)
        uncapped = _step_from(full, state, np.stack(qpos), np.stack(qvel), actions)
        for field in ("qpos", "qvel"):
            a, b = getattr(capped.data, field), getattr(uncapped.data, field)
            worst = max(worst, float(np.abs(np.asarray(a) - np.asarray(b)).max()))
    print(agent, f"capped vs uncapped line search, one step: max {worst:.3g}")
    assert worst < 1e-4


def test_c_mujoco_matches_recordings():
    """C MuJoCo on our XML reproduces the recordings: the model itself is right."""
    for agent in ("point", "car"):
        rec = _load(agent)[0]
        model = assets.load_model(agent, int(rec["level"]))
        data = mujoco.MjData(model)
        for t in range(0, 500, 25):
            data.qpos[:], data.qvel[:] = _recorded_qpos_qvel(agent, rec, t)
            data.ctrl[:] = rec["actions"][t]
            for _ in range(10):
                mujoco.mj_step(model, data)
            mujoco.mj_forward(model, data)
            assert np.abs(data.xpos[1] - rec["xpos"][t + 1]).max() < 1e-6


# Measured (float32 MJX, CPU): see the module docstring. (max, median) over files x steps.
# The Car's accelerometer/ballangvel jump at wheel impacts, so the vector bound is loose at the max
# and tight at the median. Its worst one-step position errors come from t = 0, where the wheels and
# the caster touch the floor at exactly zero distance: rounding decides which contacts are active.
# Car open loop: MJX in float64 follows the recordings from t = 1 to 2e-9 m over 50 steps, so the
# contact model is right; from t = 0 (zero-gap touchdown) float64 MJX and C MuJoCo with a 1e-9 m
# start-height change both end 1-9 cm off. In float32 the contact set keeps toggling at zero gap,
# and the Car's open-loop error grows to mm-cm: these bounds are measured float32 values, not goals.
TOLERANCES = {
    "point": {
        "one_step": {
            "pos": (2e-5, 1e-6),
            "yaw": (2e-5, 1e-6),
            "vel": (2e-4, 1e-6),
            "reward": (1e-5, 1e-7),
            "vector": (0.1, 1e-4),
        },
        "open_loop": {"max": 3e-3, "median": 3e-4},
        "open_loop_from_1": {"max": 5e-3, "median": 5e-4},
    },
    "car": {
        "one_step": {
            "pos": (1e-3, 1e-6),
            "yaw": (1e-2, 1e-5),
            "vel": (0.1, 1e-5),
            "reward": (5e-3, 1e-6),
            "vector": (12.0, 1e-3),
        },
        "open_loop": {"max": 0.15, "median": 0.04},
        "open_loop_from_1": {"max": 0.15, "median": 0.015},
    },
}
