"""Tiny configurations and synthetic batches for tests and CPU smoke runs (no env needed)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nightmare_jax.config import (
    AgentConfig,
    BehaviourConfig,
    DiscriminatorConfig,
    LookaheadConfig,
    WorldModelConfig,
)


def tiny_config(**overrides) -> AgentConfig:
    """16×16 images, deter 16, 4×4 latents, 16-unit single-layer MLPs, H = 3 (design.md §5)."""
    config = AgentConfig(
        image_size=16,
        batch_size=2,
        batch_length=8,
        world_model=WorldModelConfig(
            cnn_depth=4, deter=16, hidden=16, stoch=4, classes=4, units=16, layers=1
        ),
        behaviour=BehaviourConfig(units=16, layers=1, horizon=3),
        discriminator=DiscriminatorConfig(units=16, layers=1),
        lookahead=LookaheadConfig(horizon=3),
    )
    return dataclasses.replace(config, **overrides)


def synthetic_batch(config: AgentConfig, key: jax.Array, cost_estimate: float = 30.0) -> dict:
    """Random batch [batch_length, batch_size] in the layout of interfaces.md."""
    T, B, S, A = config.batch_length, config.batch_size, config.image_size, config.action_size
    k_image, k_action, k_reward, k_cost = jax.random.split(key, 4)
    # Smooth images (a random colour per frame plus a fixed ramp) that a tiny decoder can learn.
    colour = jax.random.uniform(k_image, (T, B, 1, 1, 3), minval=30, maxval=200)
    ramp = jnp.linspace(0, 50, S)[:, None, None] + jnp.linspace(0, 20, S)[None, :, None]
    is_first = jnp.zeros((T, B), bool).at[0].set(True)
    action = jax.random.uniform(k_action, (T, B, A), minval=-1, maxval=1)
    return {
        "image": jnp.clip(colour + ramp, 0, 255).astype(jnp.uint8),
        "action": jnp.where(is_first[..., None], 0.0, action),
        "reward": jax.random.uniform(k_reward, (T, B)),
        "cost": jax.random.bernoulli(k_cost, 0.3, (T, B)).astype(jnp.float32),
        "is_first": is_first,
        "is_last": jnp.zeros((T, B), bool),
        "is_terminal": jnp.zeros((T, B), bool),
        "cost_estimate": jnp.asarray(cost_estimate, jnp.float32),
    }


def assert_trees_close(
    got, want, rtol: float, atol: float, atol_per_leaf_scale: bool = False
) -> None:
    """Every leaf of `got` within rtol/atol of the same leaf of `want`; a failure names the leaf.

    atol_per_leaf_scale: the absolute tolerance of each leaf is atol · (1 + max|want leaf|), for
    sums whose float rounding scales with the leaf's largest entry (e.g. gradients summed in
    another order)."""
    paths = jax.tree_util.tree_flatten_with_path(want)[0]
    got_leaves = jax.tree.leaves(got)
    assert len(got_leaves) == len(paths)
    for (path, w), g in zip(paths, got_leaves, strict=True):
        name = jax.tree_util.keystr(path)
        w = np.asarray(w)
        tol = atol * (1.0 + float(np.max(np.abs(w)))) if atol_per_leaf_scale else atol
        np.testing.assert_allclose(np.asarray(g), w, rtol=rtol, atol=tol, err_msg=name)


def max_change(new, old) -> float:
    """The largest absolute difference between two trees of the same structure."""
    diffs = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), new, old)
    return max(jax.tree.leaves(diffs))


def all_finite(tree) -> bool:
    """Whether every leaf of `tree` is finite, checked on the host (jnp.isfinite would compile a
    program per leaf shape: a cold compilation cache's seconds in the tests)."""
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


def train_safe_actor(behaviour, params: dict, steps: int, lr: float = 1e-2, **loss_kwargs):
    """`steps` jitted Adam steps of `behaviour.safe_loss` on the safe actor `params` (for toy
    world models in tests): loss_kwargs are safe_loss's arguments but params and keys (`start`
    included; one key per start, from jax.random.key(4 + step)). Returns (params, the first
    step's metrics, the last step's)."""
    optimiser = optax.adam(lr)
    starts = loss_kwargs["start"]

    @jax.jit
    def update(params, opt_state, key):
        keys = jax.random.split(key, jax.tree.leaves(starts)[0].shape[0])
        loss = lambda p: behaviour.safe_loss(p, keys=keys, **loss_kwargs)
        grads, (metrics, _, _) = jax.grad(loss, has_aux=True)(params)
        updates, opt_state = optimiser.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state, metrics

    opt_state, first = optimiser.init(params), None
    for i in range(steps):
        params, opt_state, metrics = update(params, opt_state, jax.random.key(4 + i))
        first = metrics if first is None else first
    return params, first, metrics
