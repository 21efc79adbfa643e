"""Distributions of the agent: symlog two-hot heads, truncated-normal actors, unimix categoricals.

Built on distrax, with tfp's JAX `TruncatedNormal` (distrax has none) inside `distrax.Independent`.
"""

from __future__ import annotations

import distrax
import jax
import jax.numpy as jnp
import tensorflow_probability.substrates.jax as tfp

tfd = tfp.distributions

TWOHOT_LOW = -20.0  # DreamerV3's bin range, in symlog space
TWOHOT_HIGH = 20.0


def symlog(x: jax.Array) -> jax.Array:
    """sign(x)·log(1 + |x|), elementwise."""
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x: jax.Array) -> jax.Array:
    """Inverse of symlog, elementwise."""
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def twohot_bins(num_bins: int) -> jax.Array:
    """Bin centres f32[num_bins] in symlog space, evenly spaced on [-20, 20]."""
    return jnp.linspace(TWOHOT_LOW, TWOHOT_HIGH, num_bins, dtype=jnp.float32)


def twohot_encode(y: jax.Array, bins: jax.Array) -> jax.Array:
    """Two-hot weights f32[..., K] of y[...] (already in bin space) on the two nearest bins.

    The bins are evenly spaced (twohot_bins), so the lower neighbour is found by arithmetic rather
    than a search: a much smaller graph inside every head's loss.
    """
    num = bins.shape[0]
    width = (bins[-1] - bins[0]) / (num - 1)
    position = (jnp.clip(y, bins[0], bins[-1]) - bins[0]) / width
    below = jnp.clip(jnp.floor(position), 0, num - 2).astype(jnp.int32)
    weight_above = jnp.clip(position - below, 0.0, 1.0)
    return (
        jax.nn.one_hot(below, num) * (1 - weight_above)[..., None]
        + jax.nn.one_hot(below + 1, num) * weight_above[..., None]
    )


def twohot_log_prob(logits: jax.Array, target: jax.Array, bins: jax.Array) -> jax.Array:
    """log p(target) f32[...] of a symlog two-hot head with logits f32[..., K], target f32[...]."""
    weights = jax.lax.stop_gradient(twohot_encode(symlog(target), bins))
    return jnp.sum(weights * jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1), axis=-1)


def twohot_mean(logits: jax.Array, bins: jax.Array) -> jax.Array:
    """Mean prediction f32[...] of a symlog two-hot head: symexp of the expected bin."""
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
    return symexp(jnp.sum(probs * bins, axis=-1))


def unimix_logits(logits: jax.Array, unimix: float) -> jax.Array:
    """Log-probabilities f32[..., K] of softmax(logits) mixed with `unimix` of the uniform."""
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
    if unimix > 0:
        probs = (1 - unimix) * probs + unimix / probs.shape[-1]
    return jnp.log(probs)


def latent_dist(log_probs: jax.Array) -> distrax.Distribution:
    """Independent one-hot categoricals over the groups of log_probs f32[..., S, K]."""
    return distrax.Independent(distrax.OneHotCategorical(logits=log_probs), 1)


def straight_through_sample(key: jax.Array, log_probs: jax.Array) -> jax.Array:
    """One-hot sample f32[..., S, K] whose gradient is that of the probabilities."""
    sample = distrax.OneHotCategorical(logits=log_probs).sample(seed=key).astype(jnp.float32)
    probs = jnp.exp(log_probs)
    return sample + probs - jax.lax.stop_gradient(probs)


def latent_mode(log_probs: jax.Array) -> jax.Array:
    """Most likely one-hot f32[..., S, K] with straight-through probability gradients."""
    mode = jax.nn.one_hot(jnp.argmax(log_probs, axis=-1), log_probs.shape[-1])
    probs = jnp.exp(log_probs)
    return mode + probs - jax.lax.stop_gradient(probs)


def actor_params(raw: jax.Array, min_std: float, max_std: float) -> tuple[jax.Array, jax.Array]:
    """(mean, std) f32[..., A] of the actor's truncated normal from its raw output f32[..., 2A]."""
    raw = raw.astype(jnp.float32)
    mean, std = jnp.split(raw, 2, axis=-1)
    # DreamerV3's parameterisation: bounded mean, std in [min_std, max_std], wide at init.
    mean = jnp.tanh(mean)
    std = (max_std - min_std) * jax.nn.sigmoid(std + 2.0) + min_std
    return mean, std


def actor_dist(raw: jax.Array, min_std: float, max_std: float) -> distrax.Distribution:
    """Truncated normal on [-1, 1]^A from the actor head's raw output f32[..., 2A]."""
    mean, std = actor_params(raw, min_std, max_std)
    return distrax.Independent(tfd.TruncatedNormal(mean, std, -1.0, 1.0), 1)


# Largest |erf(x / √2)| kept away from ±1 in float32: samples stop at ≈5.3 std from the mean
# inside the truncation interval (tail mass < 1e-7), and erfinv's gradient stays finite.
_ERF_EDGE = 1.0 - 2.0**-23


def truncated_normal_sample(
    key: jax.Array, mean: jax.Array, std: jax.Array, low: float = -1.0, high: float = 1.0
) -> jax.Array:
    """Reparameterised sample of TruncatedNormal(mean, std, low, high) by the inverse CDF.

    x = mean + std·√2·erfinv(U(erf(α/√2), erf(β/√2))), α, β the standardised bounds: a closed form
    of a few fused elementwise ops, where tfp's sampler runs a rejection loop (a `while` per call,
    which on a GPU costs a device→host sync inside every look-ahead step). The pathwise gradient of
    the inverse CDF at fixed uniform noise is the implicit-reparameterisation gradient.
    """
    sqrt2 = jnp.sqrt(2.0).astype(jnp.float32)
    lo = jax.lax.erf((low - mean) / (std * sqrt2))
    hi = jax.lax.erf((high - mean) / (std * sqrt2))
    noise = jax.random.uniform(key, jnp.shape(mean), jnp.float32)
    u = jnp.clip(lo + (hi - lo) * noise, -_ERF_EDGE, _ERF_EDGE)
    return jnp.clip(mean + std * sqrt2 * jax.lax.erf_inv(u), low, high)


def actor_sample(key: jax.Array, raw: jax.Array, min_std: float, max_std: float) -> jax.Array:
    """Reparameterised action f32[..., A] from the actor head's raw output f32[..., 2A]."""
    mean, std = actor_params(raw, min_std, max_std)
    return truncated_normal_sample(key, mean, std)


def bernoulli_log_prob(logits: jax.Array, target: jax.Array) -> jax.Array:
    """log p(target) f32[...] of Bernoulli(logits) for target in {0, 1}."""
    return distrax.Bernoulli(logits=logits.astype(jnp.float32)).log_prob(target.astype(jnp.float32))
