"""On-device replay ring buffer: pure functions over a `Replay` pytree.

Storage is `[capacity_per_env, N, ...]` so each env's stream is contiguous in time and all N envs
are written in lockstep with one `dynamic_update_slice` per field. Images stay uint8 to keep the
buffer a quarter of its float size. Under pmap every device holds its own buffer of its own envs.

Sampled sequences follow docs/interfaces.md: time-major `[T, B, ...]`, `action[t]` led to
`image[t]`. They never cross the write head, so a sequence is always one contiguous stretch of one
env's stream; it may span an episode boundary, which `is_first` marks for the world model.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# What one step of N envs stores; the loop builds exactly these keys.
STEP_KEYS = ("image", "action", "reward", "cost", "is_first", "is_last", "is_terminal")


@struct.dataclass
class Replay:
    """Ring buffer of N env streams: `data[k]` is `[capacity, N, ...]`."""

    data: dict
    head: jax.Array  # int32[], next write index (shared: the envs advance in lockstep)
    size: jax.Array  # int32[], valid steps per env, min(writes, capacity)

    @property
    def capacity(self) -> int:
        """Steps stored per env."""
        return next(iter(self.data.values())).shape[0]

    @property
    def num_envs(self) -> int:
        """Env streams stored side by side."""
        return next(iter(self.data.values())).shape[1]


def step_spec(num_envs: int, image_size: int, action_size: int) -> dict:
    """The `jax.ShapeDtypeStruct` of one inserted step batch over `num_envs` envs."""
    n = num_envs
    return {
        "image": jax.ShapeDtypeStruct((n, image_size, image_size, 3), jnp.uint8),
        "action": jax.ShapeDtypeStruct((n, action_size), jnp.float32),
        "reward": jax.ShapeDtypeStruct((n,), jnp.float32),
        "cost": jax.ShapeDtypeStruct((n,), jnp.float32),
        "is_first": jax.ShapeDtypeStruct((n,), jnp.bool_),
        "is_last": jax.ShapeDtypeStruct((n,), jnp.bool_),
        "is_terminal": jax.ShapeDtypeStruct((n,), jnp.bool_),
    }


def init(capacity: int, spec: dict) -> Replay:
    """An empty buffer holding `capacity` steps of every env in `spec` (a `step_spec` dict)."""
    if capacity < 1:
        raise ValueError(f"replay capacity per env must be >= 1, got {capacity}")
    data = {k: jnp.zeros((capacity, *s.shape), s.dtype) for k, s in spec.items()}
    return Replay(data=data, head=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(replay: Replay, step: dict) -> Replay:
    """Write one step of all N envs (each value `[N, ...]`) at the head and advance it."""
    if set(step) != set(replay.data):
        raise ValueError(f"replay.add expects keys {sorted(replay.data)}, got {sorted(step)}")
    data = {}
    for k, buf in replay.data.items():
        value = jnp.asarray(step[k], buf.dtype)
        if value.shape != buf.shape[1:]:
            raise ValueError(f"replay.add: {k} has shape {value.shape}, expected {buf.shape[1:]}")
        data[k] = jax.lax.dynamic_update_index_in_dim(buf, value, replay.head, axis=0)
    capacity = replay.capacity
    return Replay(
        data=data,
        head=(replay.head + 1) % capacity,
        size=jnp.minimum(replay.size + 1, capacity),
    )


def can_sample(replay: Replay, length: int) -> jax.Array:
    """bool[]: whether every env holds at least one full sequence of `length` steps."""
    return replay.size >= length


def sample(replay: Replay, key: jax.Array, batch_size: int, length: int) -> dict:
    """Draw `batch_size` sequences of `length` steps: a dict of time-major `[T, B, ...]` arrays.

    Start points are uniform over the valid window of a uniformly drawn env; the window ends at the
    write head so no sequence mixes the newest and the oldest data. The first step is marked
    `is_first` (with a zero action) because the world model has no state from before it.
    Needs `can_sample(replay, length)`; before that the draws repeat the oldest steps.
    """
    if length > replay.capacity:
        raise ValueError(f"sequence length {length} exceeds replay capacity {replay.capacity}")
    env_key, start_key = jax.random.split(key)
    capacity = replay.capacity
    env = jax.random.randint(env_key, (batch_size,), 0, replay.num_envs)
    # Offsets from the oldest valid step; while filling, head == size so the oldest is index 0.
    max_offset = jnp.maximum(replay.size - length, 0)
    offset = jax.random.randint(start_key, (batch_size,), 0, max_offset + 1)
    start = replay.head - replay.size + offset
    time = (start[None, :] + jnp.arange(length)[:, None]) % capacity  # [T, B]
    batch = {k: buf[time, env[None, :]] for k, buf in replay.data.items()}
    batch["is_first"] = batch["is_first"].at[0].set(True)
    batch["action"] = batch["action"].at[0].set(0.0)
    return batch
