"""Optimisers of the agent: Adam after gradient clipping by the global norm.

The global norm is computed here, not with optax's `clip_by_global_norm` / `tree.norm`: those
square every leaf elementwise and sum, and with the default preset at batch 64 XLA's GPU compiler
rejected the whole train step ("Expected instruction to have shape equal to f32[], actual shape
is f32[1]", jax 0.11.2, on H100s and an H200; on the H200 the message named `square(param
f32[1])` inside optax's `clip_by_global_norm`; each of the five updates compiled alone, the train
step did not). One dot product per leaf computes the same number, and with it monkeypatched into
optax the batch-64 train step compiled (H200). Same values and the same optimiser state
(`EmptyState` for the clip), so checkpoints written with optax's clip restore unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def global_norm(tree) -> jax.Array:
    """√(Σ x²) over every element of every leaf, as one vector dot product per leaf (f32[])."""
    total = jnp.zeros((), jnp.float32)
    for leaf in jax.tree.leaves(tree):
        flat = jnp.ravel(leaf).astype(jnp.float32)
        total = total + jnp.vdot(flat, flat)
    return jnp.sqrt(total)


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
    """Scale updates by max_norm / ‖updates‖ where that norm exceeds max_norm (optax's rule)."""

    def init(params):
        del params
        return optax.EmptyState()

    def update(updates, state, params=None):
        del params
        norm = global_norm(updates)
        keep = norm < max_norm
        scale = jnp.where(keep, 1.0, max_norm / jnp.where(keep, 1.0, norm))
        return jax.tree.map(lambda u: (u * scale).astype(u.dtype), updates), state

    return optax.GradientTransformation(init, update)


def adam(lr: float, eps: float, clip: float) -> optax.GradientTransformation:
    """Adam(lr, eps) on gradients clipped to global norm `clip`."""
    return optax.chain(clip_by_global_norm(clip), optax.adam(lr, eps=eps))
