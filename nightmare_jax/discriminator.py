"""Behaviour imitation (spec §3): the action discriminator and the safe actor's imitation terms.

D(s, a) = P(a came from the control actor | s). It is trained with binary cross-entropy on the start
states of the batch (label 1 for a ~ π_φ, 0 for a ~ π_ρ, actions stop-gradiented). The safe actor
then maximises D of its own reparameterised actions; `kl` and `logprob` are the paper's ablations.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import distrax
import jax
import jax.numpy as jnp

from nightmare_jax import networks
from nightmare_jax.config import DiscriminatorConfig

# penalty(safe_params, features[H+1, M, F], safe_actions[H, M, A], weight[H, M]) -> f32[]
ImitationPenalty = Callable[[dict, jax.Array, jax.Array, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class Discriminator:
    """MLP on concat(s, a) → logit of D(s, a)."""

    config: DiscriminatorConfig
    dtype: str = "float32"

    @property
    def net(self) -> networks.MLP:
        c = self.config
        return networks.MLP(c.units, c.layers, 1, False, jnp.dtype(self.dtype))

    def init(self, key: jax.Array, feature_size: int, action_size: int) -> dict:
        """Parameters for features of size F and actions of size A."""
        return networks.init_params(
            self.net, key, jnp.zeros((1, feature_size)), jnp.zeros((1, action_size))
        )

    def logits(self, params: dict, features: jax.Array, action: jax.Array) -> jax.Array:
        """Logit f32[...] of D at features[..., F], action[..., A]."""
        return networks.apply(self.net, params, features, action)[..., 0]

    def loss(
        self,
        params: dict,
        features: jax.Array,
        control_action: jax.Array,
        safe_action: jax.Array,
    ) -> tuple[jax.Array, dict]:
        """BCE f32[] with control = 1, safe = 0 at features[M, F]; aux: metrics."""
        sg = jax.lax.stop_gradient
        features = sg(features)
        control_logits = self.logits(params, features, sg(control_action))
        safe_logits = self.logits(params, features, sg(safe_action))
        control_ll = distrax.Bernoulli(logits=control_logits).log_prob(1.0)
        safe_ll = distrax.Bernoulli(logits=safe_logits).log_prob(0.0)
        loss = -0.5 * (control_ll.mean() + safe_ll.mean())
        accuracy = 0.5 * ((control_logits > 0).mean() + (safe_logits <= 0).mean())
        metrics = {
            "disc/loss": loss,
            "disc/accuracy": accuracy.astype(jnp.float32),
            "disc/control_prob": jax.nn.sigmoid(control_logits).mean(),
            "disc/safe_prob": jax.nn.sigmoid(safe_logits).mean(),
        }
        return loss, metrics


def discriminator_penalty(disc: Discriminator, disc_params: dict) -> ImitationPenalty:
    """−mean_t w_t D(s_t, a_t) over the safe rollout (the paper's behaviour-cloning term), or
    −mean_t w_t log D(s_t, a_t) with `objective="log"`.

    With "prob" the gradient through the sigmoid is D(1 − D)·∇logit, which vanishes once the
    discriminator tells the two actors apart (D → 0); "log" keeps (1 − D)·∇logit.
    """
    disc_params = jax.lax.stop_gradient(disc_params)
    objective = disc.config.objective

    def penalty(safe_params, features, actions, weight):
        del safe_params
        logits = disc.logits(disc_params, features[:-1], actions)
        if objective == "log":
            return -jnp.mean(weight * jax.nn.log_sigmoid(logits))
        return -jnp.mean(weight * jax.nn.sigmoid(logits))

    return penalty


def kl_penalty(safe_dist, control_dist) -> ImitationPenalty:
    """Monte-Carlo KL(π_ρ ‖ π_φ) at the start states, with a reparameterised a ~ π_ρ.

    safe_dist(params, features) and control_dist(features) build the policies; the caller closes
    control_dist over stop-gradiented control parameters.
    """

    def penalty(safe_params, features, actions, weight):
        del weight
        start, action = features[0], actions[0]  # a_0 is a reparameterised draw of π_ρ(s_0)
        safe_ll = safe_dist(safe_params, start).log_prob(action)
        return jnp.mean(safe_ll - control_dist(start).log_prob(action))

    return penalty


def logprob_penalty(safe_dist, control_action: jax.Array) -> ImitationPenalty:
    """−mean log π_ρ(a_φ | s_0) with a_φ[M, A] ~ π_φ(·|s_0) drawn by the caller."""
    control_action = jax.lax.stop_gradient(control_action)

    def penalty(safe_params, features, actions, weight):
        del actions, weight
        return -jnp.mean(safe_dist(safe_params, features[0]).log_prob(control_action))

    return penalty


def no_penalty() -> ImitationPenalty:
    """The `none` ablation: no imitation term."""
    return lambda safe_params, features, actions, weight: jnp.zeros((), jnp.float32)
