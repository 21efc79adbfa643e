"""Lagrange multiplier (spec §4) and the online episodic-cost estimate C_k that drives it.

λ_{k+1} = clip(λ_k + α·(C_k − b), λ_min, λ_max): the standard ascent direction of
max_π min_{λ≥0} J − λ(J_c − b). The paper prints the opposite sign, which would lower λ while cost
exceeds the budget.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from nightmare_jax.config import LagrangeConfig


@struct.dataclass
class LagrangeState:
    """The multiplier λ_p f32[]."""

    multiplier: jax.Array

    @classmethod
    def create(cls, config: LagrangeConfig) -> LagrangeState:
        """λ_p = config.initial."""
        return cls(jnp.asarray(config.initial, jnp.float32))


def update(state: LagrangeState, cost_estimate: jax.Array, config: LagrangeConfig) -> LagrangeState:
    """One dual ascent step on λ_p from the episodic cost estimate C_k f32[]."""
    step = config.step_size * (jnp.asarray(cost_estimate, jnp.float32) - config.budget)
    return LagrangeState(jnp.clip(state.multiplier + step, config.minimum, config.maximum))


@struct.dataclass
class CostTracker:
    """Ring buffer of the last `window` per-step costs of every env: costs f32[window, N]."""

    costs: jax.Array
    index: jax.Array  # int32[], next slot to write
    count: jax.Array  # int32[], filled slots (≤ window)

    @staticmethod
    def init(num_envs: int, window: int) -> CostTracker:
        """Empty tracker for N envs and a window of l agent steps."""
        return CostTracker(
            jnp.zeros((window, num_envs), jnp.float32),
            jnp.zeros((), jnp.int32),
            jnp.zeros((), jnp.int32),
        )

    @staticmethod
    def update(tracker: CostTracker, cost: jax.Array) -> CostTracker:
        """Record the per-step cost f32[N] of every env."""
        window = tracker.costs.shape[0]
        costs = tracker.costs.at[tracker.index].set(cost.astype(jnp.float32))
        return CostTracker(
            costs, (tracker.index + 1) % window, jnp.minimum(tracker.count + 1, window)
        )

    @staticmethod
    def estimate(tracker: CostTracker, episode_length: int) -> jax.Array:
        """C_k f32[]: mean per-step cost over the window and envs × episode length (0 if empty)."""
        window = tracker.costs.shape[0]
        filled = (jnp.arange(window) < tracker.count).astype(jnp.float32)
        total = jnp.sum(tracker.costs * filled[:, None])
        num = jnp.maximum(tracker.count, 1) * tracker.costs.shape[1]
        return total / num * episode_length
