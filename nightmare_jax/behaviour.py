"""Actors and critics trained in imagination (spec §2): λ-returns, return normalisation, losses.

The functions here see the world model only through `Dynamics`, a bundle of pure callables closed
over its parameters. The agent passes the real RSSM; tests pass toy models whose cost is known.
Gradients reach the actors through the dynamics (DreamerV2's dynamics backprop for continuous
actions): imagined latents are differentiable functions of the actions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from nightmare_jax import distributions as dists
from nightmare_jax import networks
from nightmare_jax.config import BehaviourConfig
from nightmare_jax.keys import map_keys, split_keys


class Dynamics(NamedTuple):
    """The world model as pure callables on latents (any pytree with leading dims [...])."""

    step: Callable[[Any, jax.Array, jax.Array], Any]  # (latent, action[..., A], keys[...])
    features: Callable[[Any], jax.Array]  # latent → f32[..., F]
    reward: Callable[[Any], jax.Array]  # latent → f32[...], reward earned on reaching it
    cost: Callable[[Any], jax.Array]  # latent → f32[...]
    cont: Callable[[Any], jax.Array]  # latent → continue probability f32[...]


class Trajectory(NamedTuple):
    """An imagined rollout: latents [H+1, M] (start first) and actions [H, M, A]."""

    latents: Any
    actions: jax.Array


class ImagineCarry(NamedTuple):
    """Carry of the imagination scan."""

    latent: Any


class LambdaCarry(NamedTuple):
    """Carry of the reverse λ-return scan: the return of the following step."""

    next_return: jax.Array


class CriticTargets(NamedTuple):
    """What a critic regresses on: features[H, M, F], λ-returns[H, M], weights[H, M]."""

    features: jax.Array
    returns: jax.Array
    weight: jax.Array


class Rollout(NamedTuple):
    """An imagined rollout with what the losses need: [H+1, M] features, [H, M] the rest."""

    trajectory: Trajectory
    features: jax.Array
    earned: jax.Array  # reward or cost on reaching step t+1
    returns: jax.Array
    weight: jax.Array
    entropy: jax.Array
    targets: CriticTargets


@struct.dataclass
class ReturnNormState:
    """EMA of the low and high percentiles of the control λ-returns (DreamerV3)."""

    low: jax.Array
    high: jax.Array

    @classmethod
    def create(cls) -> ReturnNormState:
        """Zero-initialised percentiles."""
        return cls(jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))

    def scale(self, floor: float) -> jax.Array:
        """The divisor of the control λ-returns: max(floor, P_high − P_low)."""
        return jnp.maximum(floor, self.high - self.low)


def lambda_return(
    reward: jax.Array, discount: jax.Array, value: jax.Array, lam: float
) -> jax.Array:
    """V^λ f32[H, ...]: V_t = r_t + γ_t((1−λ)v_{t+1} + λV_{t+1}), V_H = v_H; value is [H+1, ...]."""

    def step(carry: LambdaCarry, x):
        reward_t, discount_t, value_next = x
        ret = reward_t + discount_t * ((1 - lam) * value_next + lam * carry.next_return)
        return LambdaCarry(ret), ret

    _, returns = jax.lax.scan(
        step, LambdaCarry(value[-1]), (reward, discount, value[1:]), reverse=True
    )
    return returns


_INT32_MIN = -(2**31)


def _order_keys(x: jax.Array) -> jax.Array:
    """int32 keys with the order of float32 x (−0.0 and +0.0 share a key)."""
    bits = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.int32)
    return jnp.where(bits < 0, _INT32_MIN - bits, bits)


def _from_order_keys(keys: jax.Array) -> jax.Array:
    bits = jnp.where(keys < 0, _INT32_MIN - keys, keys)
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def percentiles(x: jax.Array, qs: tuple[float, ...]) -> jax.Array:
    """f32[len(qs)]: `jnp.percentile(x, q)` (linear interpolation) of all of x for each q, without
    sorting. Each needed order statistic is found by a 32-step bisection over x's float bits (one
    count over x per step, all ranks at once). Written when the sort inside jnp.percentile was the
    suspect for batch 64's GPU compile failure; a later H100 probe cleared the sort (README,
    Known problems). Kept: it is exact, tested against np.percentile, and sorts nothing."""
    flat = _order_keys(jnp.ravel(x))
    n = flat.shape[0]
    pos = jnp.asarray(qs, jnp.float32) / 100.0 * (n - 1)
    low = jnp.floor(pos)
    ranks = jnp.concatenate([low, jnp.minimum(low + 1, n - 1)]).astype(jnp.int32)  # [2Q]
    lo = jnp.full(ranks.shape, jnp.min(flat))
    hi = jnp.full(ranks.shape, jnp.max(flat))

    def bisect(_, bounds):
        lo, hi = bounds
        mid = (lo >> 1) + (hi >> 1) + (lo & hi & 1)  # floor((lo + hi) / 2) without overflow
        count = jnp.sum(flat[None, :] <= mid[:, None], axis=1)  # [2Q]
        enough = count >= ranks + 1
        return jnp.where(enough, lo, mid + 1), jnp.where(enough, mid, hi)

    # 32 halvings take any int32 interval to one key: the smallest v with count(x ≤ v) > rank,
    # which is the rank-th smallest element itself.
    lo, _ = jax.lax.fori_loop(0, 32, bisect, (lo, hi))
    values = _from_order_keys(lo)
    below, above = jnp.split(values, 2)
    frac = pos - low
    return below * (1 - frac) + above * frac


def imagine(
    dynamics: Dynamics,
    policy: Callable[[jax.Array, jax.Array], jax.Array],
    start: Any,
    keys: jax.Array,
    horizon: int,
    unroll: int = 1,
    remat: bool = False,
) -> Trajectory:
    """Roll `policy(features[M, F], keys[M]) -> action[M, A]` for `horizon` steps from start[M].

    `remat`: the backward pass recomputes each step from its carried latent instead of storing
    the step's activations (the same numbers; less memory, one more forward pass)."""
    step_keys = split_keys(keys, horizon)  # [H, M]

    def step(carry: ImagineCarry, keys_t: jax.Array):
        action_keys, latent_keys = split_keys(keys_t, 2)
        action = policy(dynamics.features(carry.latent), action_keys)
        latent = dynamics.step(carry.latent, action, latent_keys)
        return ImagineCarry(latent), (latent, action)

    if remat:  # prevent_cse=False: inside a scan, CSE cannot merge the recomputation away
        step = jax.checkpoint(step, prevent_cse=False)
    _, (latents, actions) = jax.lax.scan(step, ImagineCarry(start), step_keys, unroll=unroll)
    latents = jax.tree.map(lambda s, x: jnp.concatenate([s[None], x], 0), start, latents)
    return Trajectory(latents, actions)


def replay_targets(
    features: jax.Array,
    earned: jax.Array,
    is_first: jax.Array,
    is_terminal: jax.Array,
    value: jax.Array,
    discount: float,
    lam: float,
) -> CriticTargets:
    """λ-return targets along real replay sequences (DreamerV3's replay value loss).

    features[T, B, F] are the posterior features of the batch, earned[T, B] the signal received on
    reaching step t (the same units as the world model's head predicts), value[T, B] the slow
    critic there. Step t's target is c_{t+1} + γ_t((1−λ)v_{t+1} + λV_{t+1}) with γ_t = γ at
    non-terminal t+1 and 0 at terminal t+1. Where step t+1 starts a new episode (the replay's
    sequences run across episodes) the transition t → t+1 is not real: step t gets no target
    (weight 0) and the next step's return is not carried back past it. Returns [T−1, B] targets.
    """
    nxt = lambda x: x[1:].astype(jnp.float32)
    gamma = discount * (1.0 - nxt(is_terminal))
    cut = nxt(is_first)

    def step(carry: LambdaCarry, x):
        reward_t, gamma_t, value_t, value_next, cut_t = x
        ret = reward_t + gamma_t * ((1 - lam) * value_next + lam * carry.next_return)
        ret = jnp.where(cut_t > 0, value_t, ret)  # no real successor: keep the bootstrap
        return LambdaCarry(ret), ret

    xs = (nxt(earned), gamma, value[:-1], value[1:], cut)
    _, returns = jax.lax.scan(step, LambdaCarry(value[-1]), xs, reverse=True)
    return CriticTargets(
        jax.lax.stop_gradient(features[:-1]), jax.lax.stop_gradient(returns), 1.0 - cut
    )


def discount_weights(discount: jax.Array) -> jax.Array:
    """Cumulative discount f32[H, M] before each step (1 at t = 0), stop-gradiented."""
    ones = jnp.ones_like(discount[:1])
    return jax.lax.stop_gradient(jnp.cumprod(jnp.concatenate([ones, discount[:-1]], 0), 0))


def gather_all(x: jax.Array, axis_name: str | None) -> jax.Array:
    """x from every device along axis_name, concatenated on axis 1 (x itself off pmap)."""
    if axis_name is None:
        return x
    return jax.lax.all_gather(x, axis_name, axis=1, tiled=True)


@dataclasses.dataclass(frozen=True)
class Behaviour:
    """Actor and critic networks and their imagination losses."""

    config: BehaviourConfig
    action_size: int
    bins: int
    dtype: str = "float32"
    axis_name: str | None = None
    unroll: int = 1  # lax.scan unroll of the imagination

    @property
    def actor(self) -> networks.MLP:
        c = self.config
        return networks.MLP(c.units, c.layers, 2 * self.action_size, False, jnp.dtype(self.dtype))

    @property
    def critic(self) -> networks.MLP:
        c = self.config
        return networks.MLP(c.units, c.layers, self.bins, True, jnp.dtype(self.dtype))

    def init_actor(self, key: jax.Array, feature_size: int) -> dict:
        """Actor parameters for features of size F."""
        return networks.init_params(self.actor, key, jnp.zeros((1, feature_size)))

    def init_critic(self, key: jax.Array, feature_size: int) -> dict:
        """Critic parameters for features of size F."""
        return networks.init_params(self.critic, key, jnp.zeros((1, feature_size)))

    def actor_dist(self, params: dict, features: jax.Array):
        """Truncated-normal policy over [-1, 1]^A at features[..., F]."""
        raw = networks.apply(self.actor, params, features)
        return dists.actor_dist(raw, self.config.min_std, self.config.max_std)

    def sample_action(self, params: dict, features: jax.Array, keys: jax.Array | None) -> jax.Array:
        """Reparameterised action f32[..., A]: keys[...] one per example, or one key () for all;
        keys None gives the mode."""
        if keys is None:
            return self.actor_dist(params, features).mode()
        raw = networks.apply(self.actor, params, features)
        c = self.config
        return map_keys(lambda k, r: dists.actor_sample(k, r, c.min_std, c.max_std), keys, raw)

    def critic_mean(self, params: dict, features: jax.Array) -> jax.Array:
        """Critic mean prediction f32[...] at features[..., F]."""
        logits = networks.apply(self.critic, params, features)
        return dists.twohot_mean(logits, dists.twohot_bins(self.bins))

    def rollout(self, params, dynamics, start, keys) -> Trajectory:
        """Imagine H steps under the actor with `params` from start[M], one key per start."""
        policy = lambda f, k: self.sample_action(params, f, k)
        c = self.config
        return imagine(dynamics, policy, start, keys, c.horizon, self.unroll, c.remat)

    def _imagine_pair(self, params, dynamics, starts, keys) -> tuple[Trajectory, Trajectory]:
        """Both actors' rollouts from ONE imagination scan over the concatenated starts [2M]:
        rows [:M] act with params[0] on starts[0], rows [M:] with params[1] on starts[1].

        The world-model step, the features and the key splits all act row by row, so each half
        is the rollout `rollout` gives for that actor alone (up to float rounding). Both actors
        share one network family: they run as one vmap over their stacked parameters, one
        batched kernel per layer instead of two."""
        c = self.config
        size = keys[0].shape[0]
        stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), *params)
        pair = lambda x: x.reshape((2, size) + x.shape[1:])
        sample = jax.vmap(self.sample_action)

        def policy(features, step_keys):  # features[2M, F], keys[2M] -> action[2M, A]
            action = sample(stacked, pair(features), pair(step_keys))
            return action.reshape((2 * size,) + action.shape[2:])

        start = jax.tree.map(lambda a, b: jnp.concatenate([a, b], 0), *starts)
        keys = jnp.concatenate(keys, 0)
        traj = imagine(dynamics, policy, start, keys, c.horizon, self.unroll, c.remat)
        half = lambda part: jax.tree.map(lambda x: x[:, part], traj)
        return half(slice(None, size)), half(slice(size, None))

    def _evaluate(self, params, dynamics, slow_critic, signal, traj: Trajectory) -> Rollout:
        """What the losses need of the actor's rollout `traj`: features, the discount from the
        continue head, slow-critic values, λ-returns of `signal` (reward or cost), entropy,
        weights and critic targets."""
        features = dynamics.features(traj.latents)  # [H+1, M, F]
        earned, discount, returns = self._returns(dynamics, slow_critic, signal, traj, features)
        entropy = self.actor_dist(params, features[:-1]).entropy()
        weight = discount_weights(discount)
        targets = CriticTargets(
            jax.lax.stop_gradient(features[:-1]), jax.lax.stop_gradient(returns), weight
        )
        return Rollout(traj, features, earned, returns, weight, entropy, targets)

    def control_loss(
        self,
        params: dict,
        dynamics: Dynamics,
        slow_critic: dict,
        norm: ReturnNormState,
        start: Any,
        keys: jax.Array,
    ):
        """L(φ) = mean_t w_t(−V^λ_t/scale − η H[π_φ]); aux: (metrics, norm, targets, trajectory)."""
        traj = self.rollout(params, dynamics, start, keys)
        return self._control_objective(params, dynamics, slow_critic, norm, traj)

    def _control_objective(self, params, dynamics, slow_critic, norm, traj: Trajectory):
        """control_loss on the control actor's rollout `traj`."""
        c = self.config
        r = self._evaluate(params, dynamics, slow_critic, dynamics.reward, traj)
        # Percentiles over the global batch (gathered under pmap): same scale on every device.
        flat = gather_all(
            jax.lax.stop_gradient(r.returns).reshape(r.returns.shape[0], -1), self.axis_name
        )
        decay = c.return_norm_decay
        batch_low, batch_high = percentiles(flat, (c.return_norm_low, c.return_norm_high))
        new_norm = ReturnNormState(
            decay * norm.low + (1 - decay) * batch_low,
            decay * norm.high + (1 - decay) * batch_high,
        )
        scale = new_norm.scale(c.return_norm_floor)
        loss = -jnp.mean(r.weight * (r.returns / scale + c.entropy * r.entropy))
        metrics = {
            "control/loss": loss,
            "control/entropy": r.entropy.mean(),
            "control/return": r.returns[0].mean(),
            "control/return_scale": scale,
            "control/imag_reward": r.earned.mean(),
        }
        return loss, (metrics, new_norm, r.targets, r.trajectory)

    def safe_loss(
        self,
        params: dict,
        dynamics: Dynamics,
        slow_critic: dict,
        multiplier: jax.Array,
        imitation: Callable[[dict, jax.Array, jax.Array, jax.Array], jax.Array],
        start: Any,
        keys: jax.Array,
        reward: tuple[dict, ReturnNormState] | None = None,
    ):
        """L(ρ) = mean_t w_t(λ_p C^λ_t − η H[π_ρ]) + imitation; aux: (metrics, targets, trajectory).

        The cost return is not normalised: λ_p weighs it in the env's own cost units. With
        `safe_reward` > 0, `reward` = (reward slow critic, the control actor's return norm) adds
        −safe_reward · V^λ_r/scale along the safe actor's own rollout (not the paper's loss).
        """
        traj = self.rollout(params, dynamics, start, keys)
        return self._safe_objective(
            params, dynamics, slow_critic, multiplier, imitation, traj, reward
        )

    def _safe_objective(
        self, params, dynamics, slow_critic, multiplier, imitation, traj, reward=None
    ):
        """safe_loss on the safe actor's rollout `traj`."""
        c = self.config
        r = self._evaluate(params, dynamics, slow_critic, dynamics.cost, traj)
        penalty = imitation(params, r.features, r.trajectory.actions, r.weight)
        objective = jnp.mean(r.weight * (multiplier * r.returns - c.entropy * r.entropy))
        extra = {}
        if c.safe_reward > 0:
            if reward is None:
                raise ValueError("behaviour.safe_reward > 0: safe_loss needs `reward`")
            reward_critic, norm = reward
            # The reward λ-return of the safe actor's own rollout, bootstrapped by the reward
            # critic (trained on the control actor's rollouts) and divided by the control
            # actor's return scale, which the safe actor reads but does not update.
            reward_returns = self._returns(
                dynamics, reward_critic, dynamics.reward, r.trajectory, r.features
            )[2]
            scale = jax.lax.stop_gradient(norm.scale(c.return_norm_floor))
            objective = objective - c.safe_reward * jnp.mean(r.weight * reward_returns / scale)
            extra["safe/reward_return"] = reward_returns[0].mean()
        loss = objective + c.imitation_scale * penalty
        metrics = {
            "safe/loss": loss,
            "safe/entropy": r.entropy.mean(),
            "safe/cost_return": r.returns[0].mean(),
            "safe/imitation": penalty,
            "safe/imag_cost": r.earned.mean(),
            **extra,
        }
        return loss, (metrics, r.targets, r.trajectory)

    def _returns(self, dynamics, slow_critic, signal, traj: Trajectory, features: jax.Array):
        """(earned, discount, λ-returns), each [H, M], of `signal` along `traj`, bootstrapped by
        `slow_critic` at the rollout's features [H+1, M, F]."""
        c = self.config
        reached = jax.tree.map(lambda x: x[1:], traj.latents)  # what each action led to
        discount = c.discount * dynamics.cont(reached)
        value = self.critic_mean(slow_critic, features)
        earned = signal(reached)
        return earned, discount, lambda_return(earned, discount, value, c.return_lambda)

    def joint_loss(
        self,
        params: tuple[dict, dict],
        dynamics: Dynamics,
        control: tuple[dict, ReturnNormState],
        safe: tuple[dict, jax.Array, Callable],
        starts: tuple[Any, Any],
        keys: tuple[jax.Array, jax.Array],
    ):
        """control_loss + safe_loss from ONE imagination scan (`behaviour.joint_imagination`).

        params = (control actor, safe actor); control = (reward slow critic, return norm);
        safe = (cost slow critic, λ_p, imitation penalty[, reward]) with safe_loss's `reward`
        as a fourth element when `safe_reward` > 0; starts and keys: (control, safe),
        each [M], as control_loss and safe_loss take them. Each actor's loss sees only its own
        half of the rollout, so the gradient w.r.t. each actor is the one its own loss gives.
        aux: (control_loss's aux, safe_loss's aux).
        """
        control_traj, safe_traj = self._imagine_pair(params, dynamics, starts, keys)
        control_loss, control_aux = self._control_objective(
            params[0], dynamics, *control, control_traj
        )
        cost_critic, multiplier, imitation, *reward = safe
        safe_loss, safe_aux = self._safe_objective(
            params[1], dynamics, cost_critic, multiplier, imitation, safe_traj, *reward
        )
        return control_loss + safe_loss, (control_aux, safe_aux)

    def critic_loss(self, params: dict, targets: CriticTargets) -> jax.Array:
        """Two-hot log loss f32[] of the critic on λ-return targets, discount-weighted."""
        logits = networks.apply(self.critic, params, targets.features)
        log_prob = dists.twohot_log_prob(logits, targets.returns, dists.twohot_bins(self.bins))
        return -jnp.mean(targets.weight * log_prob)
