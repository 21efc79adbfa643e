"""Trace-time checks of what the agent is fed: wrong shapes or dtypes fail with the field named.

Shapes and dtypes are static under jit, so these run once per compilation and cost nothing after.
"""

from __future__ import annotations

import jax.numpy as jnp

from nightmare_jax.config import AgentConfig

BATCH_FIELDS = (
    "image",
    "action",
    "reward",
    "cost",
    "is_first",
    "is_last",
    "is_terminal",
    "cost_estimate",
)


def _describe(x) -> str:
    return f"{jnp.result_type(x)}{list(jnp.shape(x))}"


def _expect(name: str, x, shape: tuple, kind: str, spec: str) -> None:
    """Raise ValueError naming `name` unless x has `shape` and a dtype of `kind`."""
    dtype = jnp.result_type(x)
    ok_kind = {
        "uint8": dtype == jnp.uint8,
        "bool": dtype == jnp.bool_,
        "float": jnp.issubdtype(dtype, jnp.floating),
    }[kind]
    if tuple(jnp.shape(x)) != tuple(shape) or not ok_kind:
        raise ValueError(f"{name} must be {spec}, got {_describe(x)}")


def check_batch(config: AgentConfig, batch: dict) -> None:
    """Check a training batch against interfaces.md: time-major [T, B, ...] fields."""
    if not isinstance(batch, dict):
        raise ValueError(f"batch must be a dict with fields {BATCH_FIELDS}, got {type(batch)}")
    missing = [f for f in BATCH_FIELDS if f not in batch]
    if missing:
        raise ValueError(f"batch is missing fields {missing}; expected {BATCH_FIELDS}")
    S, A = config.image_size, config.action_size
    image = batch["image"]
    if jnp.ndim(image) != 5:
        raise ValueError(
            f"batch['image'] must be uint8[T, B, {S}, {S}, 3] (time-major), got {_describe(image)}"
        )
    T, B = jnp.shape(image)[:2]
    _expect("batch['image']", image, (T, B, S, S, 3), "uint8", f"uint8[T, B, {S}, {S}, 3]")
    _expect("batch['action']", batch["action"], (T, B, A), "float", f"float[T={T}, B={B}, {A}]")
    for name in ("reward", "cost"):
        _expect(f"batch[{name!r}]", batch[name], (T, B), "float", f"float[T={T}, B={B}]")
    for name in ("is_first", "is_last", "is_terminal"):
        _expect(f"batch[{name!r}]", batch[name], (T, B), "bool", f"bool[T={T}, B={B}]")
    _expect("batch['cost_estimate']", batch["cost_estimate"], (), "float", "float[] (a scalar)")


def check_act_inputs(config: AgentConfig, num_envs: int, image, is_first) -> None:
    """Check act()'s image uint8[N, S, S, 3] and is_first bool[N] against the policy carry's N."""
    S = config.image_size
    _expect("image", image, (num_envs, S, S, 3), "uint8", f"uint8[N={num_envs}, {S}, {S}, 3]")
    _expect("is_first", is_first, (num_envs,), "bool", f"bool[N={num_envs}]")
