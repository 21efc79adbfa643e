"""Batched environment state pytrees (arrays only; every leaf has a leading env axis N)."""

from typing import Any

import jax
from flax import struct
from mujoco import mjx


@struct.dataclass
class Observation:
    """What the agent sees: the ego camera and Safety-Gymnasium's flat state vector."""

    image: jax.Array  # uint8[N, H, W, 3]
    vector: jax.Array  # float32[N, 28] point / [N, 40] car


@struct.dataclass
class EnvState:
    """One batched env state; `step_count` counts agent steps within the current episode."""

    data: mjx.Data
    obs: Observation
    reward: jax.Array  # float32[N]
    cost: jax.Array  # float32[N]
    is_first: jax.Array  # bool[N]
    is_last: jax.Array  # bool[N]
    is_terminal: jax.Array  # bool[N], always False (Circle only truncates)
    step_count: jax.Array  # int32[N]
    key: jax.Array  # per-env PRNG keys, drawn from for the next auto-reset
    metrics: dict[str, Any]  # per-env arrays, see envs.circle.METRIC_KEYS
