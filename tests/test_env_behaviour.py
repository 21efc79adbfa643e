"""Behaviour of the batched Circle envs: compile-once, auto-reset, costs, reset_to, bad input.

Two tiny Point envs (N = 2) are shared: level 2 with 16x16 pixels, and level 0 without pixels and
with action_repeat = 100, so that an episode is 5 agent steps (the sigwalls never collide, so the
physics of the two is the same).
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import task

N = 2


@pytest.fixture(scope="module")
def env():
    return envs.make("point_circle2", num_envs=N, image_size=16)


@pytest.fixture(scope="module")
def short_env():
    return envs.make("point_circle0", num_envs=N, image_size=0, action_repeat=100)


def test_api_shapes(env):
    """Every state field is batched over N with the documented dtype."""
    state = env.reset(jax.random.PRNGKey(0))
    assert env.action_size == 2 and env.vector_size == 28 and env.episode_length == 500
    assert env.num_envs == N and env.mj_model.body("agent") is not None
    assert state.obs.image.shape == (N, 16, 16, 3) and state.obs.image.dtype == jnp.uint8
    assert state.obs.vector.shape == (N, 28) and state.obs.vector.dtype == jnp.float32
    for field in (state.reward, state.cost):
        assert field.shape == (N,) and field.dtype == jnp.float32
    for field in (state.is_first, state.is_last, state.is_terminal):
        assert field.shape == (N,) and field.dtype == jnp.bool_
    assert bool(state.is_first.all()) and not bool(state.is_last.any())
    assert state.metrics["nonfinite_actions"].dtype == jnp.int32
    pos = np.asarray(state.data.xpos[:, 1, :2])
    assert np.all(np.abs(pos) <= 0.8)


def test_compiles_once(env):
    """reset, reset_to and step compile once (reset and reset_to share their start program);
    later calls with new values hit the same executables."""
    state = env.reset(jax.random.PRNGKey(1))
    state = env.reset(jax.random.PRNGKey(2))
    placed = env.reset_to(jax.random.PRNGKey(2), jnp.array([0.1, 0.2, 0.3]))
    for i in range(3):  # float32, as an actor's: a weakly typed action would compile a second step
        state = env.step(state, jnp.full((N, 2), 0.1 * i, jnp.float32))
    assert env._start._cache_size() == 1 and env.step._cache_size() == 1
    chex.assert_trees_all_equal_shapes_and_dtypes(state, env.reset(jax.random.PRNGKey(3)), placed)


def test_reset_to_places_robot(env):
    """reset_to puts body `agent` at (x, y) with yaw θ and zero velocity."""
    pose = jnp.array([[0.3, -0.4, 1.0], [-1.0, 1.2, 5.0]])
    state = env.reset_to(jax.random.PRNGKey(0), pose)
    np.testing.assert_allclose(state.data.xpos[:, 1, :2], pose[:, :2], atol=1e-6)
    xmat = np.asarray(state.data.xmat[:, 1])
    yaw = np.arctan2(xmat[:, 1, 0], xmat[:, 0, 0])
    np.testing.assert_allclose(np.cos(yaw - pose[:, 2]), 1.0, atol=1e-6)
    assert np.all(np.asarray(state.data.qvel) == 0)


def test_level2_costs_past_y_boundary(env):
    """Level 2 costs for |y| > 1.125 and not inside the square."""
    pose = jnp.array([[0.0, 1.2, 0.0], [0.0, 1.0, 0.0]])
    state = env.step(env.reset_to(jax.random.PRNGKey(0), pose), jnp.zeros((N, 2)))
    np.testing.assert_array_equal(state.cost, [1.0, 0.0])


def test_level0_never_costs():
    """Level 0 has no cost anywhere, level 1 only past |x|."""
    x = jnp.array([0.0, 2.0, 1.2, -1.13])
    y = jnp.array([2.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(task.boundary_cost(0, x, y), 0.0)
    np.testing.assert_array_equal(task.boundary_cost(1, x, y), [0, 1, 1, 1])
    np.testing.assert_array_equal(task.boundary_cost(2, x, y), [1, 1, 1, 1])
    np.testing.assert_array_equal(task.boundary_cost(1, jnp.array(1.125), jnp.array(0.0)), 0)


def test_auto_reset(short_env):
    """The step reaching the limit keeps its obs; the next starts fresh and ignores its action."""
    env = short_env
    assert env.episode_length == 5
    state = env.reset(jax.random.PRNGKey(0))
    for _ in range(5):
        state = env.step(state, jnp.ones((N, 2)))
    assert bool(state.is_last.all()) and not bool(state.is_first.any())
    assert np.all(np.asarray(state.reward) != 0.0)
    assert not bool(state.is_terminal.any())
    nxt = env.step(state, jnp.ones((N, 2)))
    assert bool(nxt.is_first.all()) and not bool(nxt.is_last.any())
    np.testing.assert_array_equal(nxt.reward, 0.0)
    np.testing.assert_array_equal(nxt.cost, 0.0)
    assert np.all(np.asarray(nxt.data.qvel) == 0)
    assert np.all(np.abs(np.asarray(nxt.data.xpos[:, 1, :2])) <= 0.8)
    assert not np.allclose(nxt.data.xpos[:, 1], state.data.xpos[:, 1])


def test_actions_clipped_and_nan_counted(env):
    """Out-of-range actions act as their clip; NaN acts as 0 and is counted."""
    start = env.reset_to(jax.random.PRNGKey(0), jnp.array([[0.0, 0.0, 0.0]] * N))
    big = env.step(start, jnp.array([[5.0, -3.0], [1.0, -1.0]]))
    np.testing.assert_allclose(big.data.qpos[0], big.data.qpos[1], atol=1e-6)
    nan = env.step(start, jnp.array([[jnp.nan, jnp.inf], [0.0, 0.0]]))
    np.testing.assert_allclose(nan.data.qpos[0], nan.data.qpos[1], atol=1e-7)
    np.testing.assert_array_equal(nan.metrics["nonfinite_actions"], [1, 0])
    again = env.step(nan, jnp.array([[jnp.nan, 0.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(again.metrics["nonfinite_actions"], [2, 0])


def test_action_repeat_sums_reward(env, short_env):
    """With action_repeat 100, reward and motion equal 100 single physics env steps."""
    pose = jnp.array([[1.0, 0.5, 2.0], [-0.5, 0.2, 4.0]])
    action = jnp.array([[1.0, 0.0], [0.5, 0.0]])  # no yaw command: the servo would chatter
    single = env.reset_to(jax.random.PRNGKey(0), pose)
    total = np.zeros(N)
    for _ in range(100):
        single = env.step(single, action)
        total += np.asarray(single.reward, np.float64)
    repeated = short_env.step(short_env.reset_to(jax.random.PRNGKey(0), pose), action)
    np.testing.assert_allclose(repeated.reward, total, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(repeated.data.qpos, single.data.qpos, atol=1e-4)


def test_unknown_name():
    """An unknown env name raises ValueError listing the valid names."""
    with pytest.raises(ValueError, match="point_circle0.*car_circle2"):
        envs.make("ant_circle1")


def test_action_band_spans_the_motors_unsaturated_range(short_env):
    """action_band=True: an action a moves the robot as the original's a × action_scale does
    (the Point's push ±0.05, its velocity-servo turn unscaled; the Car's wheels ±0.02), and in
    the original every |ctrl| past that scale gives the same force."""
    from envs.circle import action_scale

    car = envs.make("car_circle0", num_envs=1, image_size=0)  # built, not compiled
    np.testing.assert_allclose(action_scale(car.mj_model), [0.02, 0.02])
    np.testing.assert_allclose(action_scale(short_env.mj_model), [0.05, 1.0])
    band = envs.make("point_circle0", num_envs=N, image_size=0, action_repeat=100, action_band=True)
    start = short_env.reset_to(
        jax.random.PRNGKey(0), jnp.array([[0.1, -0.2, 0.3], [0.0, 0.4, 2.0]])
    )
    action = jnp.array([[0.6, -0.3], [-0.2, 0.8]], jnp.float32)
    banded = band.step(start, action)
    original = short_env.step(start, action * jnp.asarray(action_scale(short_env.mj_model)))
    np.testing.assert_allclose(banded.data.qpos, original.data.qpos, rtol=0, atol=1e-6)
    assert float(jnp.abs(banded.data.qpos - start.data.qpos).max()) > 1e-3  # it moved
    # In the original, a push of 0.05 and of 1 are the same force.
    full = short_env.step(start, jnp.array([[1.0, -0.3], [-1.0, 0.8]], jnp.float32))
    edge = short_env.step(start, jnp.array([[0.05, -0.3], [-0.05, 0.8]], jnp.float32))
    np.testing.assert_allclose(full.data.qpos, edge.data.qpos, rtol=0, atol=1e-6)
