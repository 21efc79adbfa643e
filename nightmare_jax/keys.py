"""PRNG key helpers: typed keys, and one key per example so results do not depend on sharding."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def as_key(key: jax.Array) -> jax.Array:
    """A typed PRNG key from either a typed key or a raw uint32[2] key."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(key)


def keys_like(key: jax.Array | None, lead: tuple[int, ...]) -> jax.Array | None:
    """One key per example with leading shape `lead` (None stays None)."""
    if key is None:
        return None
    return jax.random.split(as_key(key), math.prod(lead)).reshape(lead)


def map_keys(fn, keys: jax.Array, *arrays: jax.Array):
    """fn(key, *rows) for every key in keys[...]; arrays share keys' leading shape.

    A single key (shape ()) is used for the whole batch at once: fn(key, *arrays). That is the
    acting path (fewer, larger random kernels); training passes one key per example.
    """
    if keys.ndim == 0:
        return fn(keys, *arrays)
    lead = keys.shape
    flat = [a.reshape((-1,) + a.shape[len(lead) :]) for a in arrays]
    out = jax.vmap(fn)(keys.reshape(-1), *flat)
    return jax.tree.map(lambda x: x.reshape(lead + x.shape[1:]), out)


def split_keys(keys: jax.Array, num: int) -> jax.Array:
    """Split every key of keys[...] into `num`: returns keys[num, ...] (time-major)."""
    return jnp.moveaxis(
        jax.vmap(lambda k: jax.random.split(k, num))(keys.reshape(-1)), 1, 0
    ).reshape((num,) + keys.shape)
