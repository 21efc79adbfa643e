"""Replay ring buffer: layout, wrap-around, and sequences that never cross the write head."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import replay


def _fill(capacity, num_envs, steps):
    """A buffer where every stored field encodes (time, env) so samples can be checked exactly."""
    spec = replay.step_spec(num_envs, image_size=2, action_size=2)
    buf = replay.init(capacity, spec)
    add = jax.jit(replay.add)
    for t in range(steps):
        env = np.arange(num_envs)
        step = {
            "image": np.full((num_envs, 2, 2, 3), t % 256, np.uint8),
            "action": np.stack([np.full(num_envs, t), env], -1).astype(np.float32),
            "reward": np.full(num_envs, t, np.float32),
            "cost": env.astype(np.float32),
            "is_first": np.full(num_envs, t == 0),
            "is_last": np.zeros(num_envs, bool),
            "is_terminal": np.zeros(num_envs, bool),
        }
        buf = add(buf, step)
    return buf


def test_layout_and_counters():
    buf = _fill(capacity=5, num_envs=3, steps=7)
    assert buf.data["image"].shape == (5, 3, 2, 2, 3) and buf.data["image"].dtype == jnp.uint8
    assert int(buf.head) == 2 and int(buf.size) == 5
    # Steps 5, 6 overwrote slots 0, 1; slots 2..4 still hold steps 2..4.
    np.testing.assert_array_equal(np.asarray(buf.data["reward"][:, 0]), [5, 6, 2, 3, 4])


@pytest.mark.parametrize("steps", [6, 13])  # filling, and wrapped around
def test_sample_is_contiguous_and_behind_head(steps):
    capacity, num_envs, length, batch = 8, 3, 4, 64
    buf = _fill(capacity, num_envs, steps)
    out = jax.jit(replay.sample, static_argnums=(2, 3))(buf, jax.random.key(0), batch, length)
    assert out["image"].shape == (length, batch, 2, 2, 3)
    assert out["action"].shape == (length, batch, 2)
    times = np.asarray(out["reward"])  # [T, B]: the write time of each step
    env = np.asarray(out["cost"])
    np.testing.assert_array_equal(np.diff(times, axis=0), 1)  # consecutive, never wrapped
    assert (env == env[:1]).all()  # one env per sequence
    oldest = max(0, steps - capacity)
    assert times.min() >= oldest and times.max() <= steps - 1
    assert set(np.unique(env)) == set(range(num_envs))
    # The first step is a fresh start for the world model.
    assert np.asarray(out["is_first"][0]).all()
    np.testing.assert_array_equal(np.asarray(out["action"][0]), 0.0)
    np.testing.assert_array_equal(np.asarray(out["action"][1:, :, 0]), times[1:])


def test_sample_covers_window_and_bad_input():
    buf = _fill(capacity=6, num_envs=1, steps=6)
    out = replay.sample(buf, jax.random.key(1), 400, 3)
    starts = set(np.asarray(out["reward"][0]).tolist())
    assert starts == {0.0, 1.0, 2.0, 3.0}
    assert bool(replay.can_sample(buf, 6)) and not bool(replay.can_sample(buf, 7))
    with pytest.raises(ValueError, match="exceeds replay capacity"):
        replay.sample(buf, jax.random.key(1), 2, 7)
    with pytest.raises(ValueError, match="expects keys"):
        replay.add(buf, {"image": np.zeros((1, 2, 2, 3), np.uint8)})
