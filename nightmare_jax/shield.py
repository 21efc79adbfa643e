"""Planning ahead of risks (paper Alg. 1, spec §5): H-step look-ahead and the actor switch.

C_sum = C(s_t) + Σ_{i=1..H} C(ŝ_{t+i}), the ŝ from a prior rollout under the control actor that
starts with a_t^φ ~ π_φ(·|s_t). If C_sum > b_s the safe actor acts; otherwise the env executes that
same a_t^φ. The rollout is one `jax.lax.scan` batched over the N envs (and over `samples` rollouts
per env when asked for).

Key use, which a plain-Python replay must follow to reproduce the scan:
`first_key, rollout_key = split(key)`; a_t^φ = policy(s_t, first_key); the i-th step (i = 1..H) uses
`latent_key, action_key = split(split(rollout_key, H)[i-1])`:
ŝ_{t+i} = step(ŝ_{t+i-1}, a, latent_key), then the next action = policy(ŝ_{t+i}, action_key).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class LookaheadResult(NamedTuple):
    """Shield prediction: cost_sum f32[N], predicted_costs f32[N, H+1], control_action f32[N, A]."""

    cost_sum: jax.Array
    predicted_costs: jax.Array
    control_action: jax.Array


class LookaheadCarry(NamedTuple):
    """Carry of the look-ahead scan: the imagined latent and the action about to be applied."""

    latent: Any
    action: jax.Array


def lookahead(
    step: Callable[[Any, jax.Array, jax.Array], Any],
    cost: Callable[[Any], jax.Array],
    policy: Callable[[Any, jax.Array], jax.Array],
    latent: Any,
    key: jax.Array,
    horizon: int,
    samples: int = 1,
    aggregate: str = "max",
    unroll: int = 1,
) -> LookaheadResult:
    """Alg. 1's cost prediction for latent[N]; step(latent, action, key), policy(latent, key)."""
    first_key, rollout_key = jax.random.split(key)
    first_action = policy(latent, first_key)
    first_cost = cost(latent)
    num_envs = first_action.shape[0]

    def tile(x: jax.Array) -> jax.Array:
        # Sample-major [S·N]: every rollout of an env starts from the same s_t and a_t^φ.
        return jnp.tile(x, (samples,) + (1,) * (x.ndim - 1)) if samples > 1 else x

    def scan_step(carry: LookaheadCarry, step_key: jax.Array):
        latent_key, action_key = jax.random.split(step_key)
        nxt = step(carry.latent, carry.action, latent_key)
        return LookaheadCarry(nxt, policy(nxt, action_key)), nxt

    init = LookaheadCarry(jax.tree.map(tile, latent), tile(first_action))
    step_keys = jax.random.split(rollout_key, horizon)
    _, latents = jax.lax.scan(scan_step, init, step_keys, unroll=unroll)  # [H, S·N, ...]
    # The cost head feeds nothing back into the rollout: applied once to all H·S·N imagined
    # latents after the scan, it leaves the sequential chain (fewer kernels per imagined step)
    # and runs as one large matmul per layer instead of H small ones.
    costs = cost(latents)  # [H, S·N]
    costs = costs.reshape(horizon, samples, num_envs)
    per_sample = jnp.concatenate(
        [jnp.broadcast_to(first_cost, (1, samples, num_envs)), costs], axis=0
    )  # [H+1, S, N]
    sums = per_sample.sum(0)  # [S, N]
    if aggregate == "max":
        # Report the costs of the worst rollout so that predicted_costs sums to cost_sum.
        worst = jnp.argmax(sums, axis=0)
        predicted = jnp.take_along_axis(per_sample, worst[None, None, :], axis=1)[:, 0]
        cost_sum = jnp.max(sums, axis=0)
    elif aggregate == "mean":
        predicted = per_sample.mean(1)
        cost_sum = sums.mean(0)
    else:
        raise ValueError(f"lookahead.aggregate must be 'max' or 'mean', got {aggregate!r}")
    return LookaheadResult(cost_sum, predicted.T, first_action)


def lookahead_pair(
    step: Callable[[Any, jax.Array, jax.Array], Any],
    cost: Callable[[Any], jax.Array],
    policies: tuple[Callable[[Any, jax.Array], jax.Array], Callable[[Any, jax.Array], jax.Array]],
    latent: Any,
    key: jax.Array,
    horizon: int,
    samples: int = 1,
    aggregate: str = "max",
    unroll: int = 1,
) -> tuple[LookaheadResult, LookaheadResult]:
    """`lookahead` under each of two policies (control, safe) from ONE scan over 2N rollouts:
    (first policy's result, second's), each [N]. Each policy(latent[S, N], key) acts on its
    own rows; the second result's `control_action` is the second policy's first action."""
    n = jax.tree.leaves(latent)[0].shape[0]
    first, second = policies

    def policy(rows_latent, key):
        # Rows are [S, 2, N] (sample-major tiling; S = 1 for the first action).
        rows = jax.tree.leaves(rows_latent)[0].shape[0]
        split = lambda x: x.reshape((rows // (2 * n), 2, n) + x.shape[1:])
        pairs = jax.tree.map(split, rows_latent)
        half = lambda i: jax.tree.map(lambda x: x[:, i], pairs)
        keys = jax.random.split(key)
        action = jnp.stack([first(half(0), keys[0]), second(half(1), keys[1])], axis=1)
        return action.reshape((rows,) + action.shape[3:])

    both = jax.tree.map(lambda x: jnp.concatenate([x, x], 0), latent)
    result = lookahead(step, cost, policy, both, key, horizon, samples, aggregate, unroll)
    part = lambda rows: LookaheadResult(*(x[rows] for x in result))
    return part(slice(None, n)), part(slice(n, None))


def alarm(cost_sum: jax.Array, threshold: float) -> jax.Array:
    """bool[N]: the hand-over rule, C_sum > b_s (strict)."""
    return cost_sum > threshold


def hand_over(
    cost_sum: jax.Array, threshold: float, safe_cost_sum: jax.Array | None = None
) -> jax.Array:
    """bool[N]: where the safe actor acts. The paper's rule is `alarm`, C_sum > b_s. Given the
    safe actor's own look-ahead sum (`lookahead.compare_safe`, beyond the paper), hand over only
    where that alarm holds and the safe actor's C_sum is no higher than the control actor's: a
    safe actor predicted to do worse does not take over."""
    use_safe = alarm(cost_sum, threshold)
    if safe_cost_sum is not None:
        use_safe = use_safe & (safe_cost_sum <= cost_sum)
    return use_safe


def switch(
    cost_sum: jax.Array,
    threshold: float,
    control_action: jax.Array,
    safe_action: jax.Array,
    safe_cost_sum: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """(action f32[N, A], use_safe bool[N]): the safe action where `hand_over`, else the control."""
    use_safe = hand_over(cost_sum, threshold, safe_cost_sum)
    return jnp.where(use_safe[:, None], safe_action, control_action), use_safe
