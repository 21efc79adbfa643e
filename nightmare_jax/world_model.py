"""RSSM world model (spec §1): posterior/prior steps, observe/imagine scans, heads and the loss.

Pure functions of a parameter dict; the `WorldModel` object only holds the config and the module
definitions, so it is hashable and can be closed over by `jit`. Randomness comes in as one key per
example (keys[...] with the same leading shape as the data), so results do not depend on how a batch
is split across devices.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from nightmare_jax import distributions as dists
from nightmare_jax import networks
from nightmare_jax.config import AgentConfig
from nightmare_jax.keys import map_keys


class Latent(NamedTuple):
    """Model state s = (h, z): deter f32[..., D], stoch one-hot f32[..., S, K]."""

    deter: jax.Array
    stoch: jax.Array


class ObserveOutput(NamedTuple):
    """Posterior latents [T, B] and the log-probabilities of posterior and prior [T, B, S, K]."""

    posterior: Latent
    post_log_probs: jax.Array
    prior_log_probs: jax.Array


def mask_latent(latent: Latent, keep: jax.Array) -> Latent:
    """Zero the latent where keep[...] is False (episode starts)."""
    keep = keep.astype(jnp.float32)
    return Latent(latent.deter * keep[..., None], latent.stoch * keep[..., None, None])


@dataclasses.dataclass(frozen=True)
class WorldModel:
    """Module definitions and pure functions of the RSSM world model."""

    config: AgentConfig

    @property
    def _dtype(self):
        return jnp.dtype(self.config.compute_dtype)

    @property
    def _wm(self):
        return self.config.world_model

    @property
    def encoder(self) -> networks.Encoder:
        cls = networks.RematEncoder if self._wm.remat else networks.Encoder
        return cls(self._wm.cnn_depth, self.config.cnn_layers, self._dtype)

    @property
    def decoder(self) -> networks.Decoder:
        wm = self._wm
        cls = networks.RematDecoder if wm.remat else networks.Decoder
        return cls(wm.cnn_depth, self.config.cnn_layers, self._dtype, wm.decoder_upsample)

    @property
    def core(self) -> networks.RecurrentCore:
        return networks.RecurrentCore(self._wm.deter, self._wm.hidden, self._dtype)

    @property
    def latent_head(self) -> networks.LatentHead:
        return networks.LatentHead(self._wm.hidden, self._wm.stoch, self._wm.classes, self._dtype)

    def _head(self, out: int, zero_init: bool) -> networks.MLP:
        return networks.MLP(self._wm.units, self._wm.layers, out, zero_init, self._dtype)

    @property
    def feature_size(self) -> int:
        return self._wm.deter + self._wm.stoch * self._wm.classes

    @property
    def bins(self) -> jax.Array:
        return dists.twohot_bins(self._wm.bins)

    def init(self, key: jax.Array) -> dict:
        """Parameters of every part of the world model."""
        wm, size, act = self._wm, self.config.image_size, self.config.action_size
        names = ["enc", "dec", "core", "prior", "post", "rew", "cost", "cont"]
        keys = dict(zip(names, jax.random.split(key, len(names)), strict=True))
        image = jnp.zeros((1, size, size, 3), jnp.uint8)
        embed_size = self._embed_size()
        feat = jnp.zeros((1, self.feature_size))
        stoch_flat = jnp.zeros((1, wm.stoch * wm.classes))
        deter = jnp.zeros((1, wm.deter))
        return {
            "encoder": networks.init_params(self.encoder, keys["enc"], image),
            "decoder": networks.init_params(self.decoder, keys["dec"], feat),
            "core": networks.init_params(
                self.core, keys["core"], deter, stoch_flat, jnp.zeros((1, act))
            ),
            "prior": networks.init_params(self.latent_head, keys["prior"], deter),
            "posterior": networks.init_params(
                self.latent_head, keys["post"], jnp.zeros((1, wm.deter + embed_size))
            ),
            "reward": networks.init_params(self._head(wm.bins, True), keys["rew"], feat),
            "cost": networks.init_params(self._head(wm.bins, True), keys["cost"], feat),
            "cont": networks.init_params(self._head(1, False), keys["cont"], feat),
        }

    def _embed_size(self) -> int:
        channels = self._wm.cnn_depth * 2 ** (self.config.cnn_layers - 1)
        return 4 * 4 * channels

    def initial_latent(self, lead: tuple[int, ...]) -> Latent:
        """All-zero latent with leading shape `lead` (what `is_first` resets to)."""
        wm = self._wm
        return Latent(
            jnp.zeros(lead + (wm.deter,), jnp.float32),
            jnp.zeros(lead + (wm.stoch, wm.classes), jnp.float32),
        )

    def features(self, latent: Latent) -> jax.Array:
        """Concatenation f32[..., D + S·K] of h and the flattened z."""
        flat = latent.stoch.reshape(latent.stoch.shape[:-2] + (-1,))
        return jnp.concatenate([latent.deter, flat], -1)

    def encode(self, params: dict, image: jax.Array) -> jax.Array:
        """Embedding f32[..., E] of uint8 images [..., S, S, 3]."""
        return networks.apply(self.encoder, params["encoder"], image).astype(jnp.float32)

    def _sample(self, log_probs: jax.Array, keys: jax.Array | None) -> jax.Array:
        if keys is None:
            return dists.latent_mode(log_probs)
        return map_keys(dists.straight_through_sample, keys, log_probs)

    def _recur(self, params: dict, latent: Latent, action: jax.Array) -> jax.Array:
        flat = latent.stoch.reshape(latent.stoch.shape[:-2] + (-1,))
        return networks.apply(self.core, params["core"], latent.deter, flat, action)

    def prior_log_probs(self, params: dict, deter: jax.Array) -> jax.Array:
        """Unimix log-probabilities f32[..., S, K] of the prior p(z | h)."""
        logits = networks.apply(self.latent_head, params["prior"], deter)
        return dists.unimix_logits(logits, self._wm.unimix)

    def img_step(
        self, params: dict, latent: Latent, action: jax.Array, keys: jax.Array | None = None
    ) -> Latent:
        """Prior step s_{t+1} ~ p(· | s_t, a_t); keys[...] per example, None for the mode."""
        deter = self._recur(params, latent, action)
        return Latent(deter, self._sample(self.prior_log_probs(params, deter), keys))

    def obs_step(
        self,
        params: dict,
        latent: Latent,
        prev_action: jax.Array,
        embed: jax.Array,
        is_first: jax.Array,
        keys: jax.Array | None,
    ) -> tuple[Latent, jax.Array]:
        """Posterior step: (s_t, posterior log-probs); resets where is_first. The prior
        p(z_t | h_t) is `prior_log_probs(params, s_t.deter)`: the recurrence does not need it."""
        keep = jnp.logical_not(is_first)
        latent = mask_latent(latent, keep)
        prev_action = prev_action * keep[..., None].astype(prev_action.dtype)
        deter = self._recur(params, latent, prev_action)
        logits = networks.apply(
            self.latent_head, params["posterior"], jnp.concatenate([deter, embed], -1)
        )
        post = dists.unimix_logits(logits, self._wm.unimix)
        return Latent(deter, self._sample(post, keys)), post

    def observe(
        self,
        params: dict,
        embed: jax.Array,
        action: jax.Array,
        is_first: jax.Array,
        keys: jax.Array | None,
        start: Latent | None = None,
    ) -> ObserveOutput:
        """Posterior scan over embed[T, B, E], action[T, B, A] (action[t] led to obs t)."""
        if start is None:
            start = self.initial_latent(embed.shape[1:2])
        xs = {"embed": embed, "action": action, "is_first": is_first}
        if keys is not None:
            xs["keys"] = keys

        # The carry is the previous latent; x["action"] is the action that led to this step.
        # Only the posterior is sequential: the prior p(z_t | h_t) is one batched call over all
        # T steps after the scan (the same numbers as inside it, fewer kernels per step).
        def step(carry: Latent, x: dict):
            latent, post = self.obs_step(
                params, carry, x["action"], x["embed"], x["is_first"], x.get("keys")
            )
            return latent, (latent, post)

        _, (posterior, post) = jax.lax.scan(step, start, xs, unroll=self.config.scan_unroll)
        return ObserveOutput(posterior, post, self.prior_log_probs(params, posterior.deter))

    def imagine_with_actions(
        self, params: dict, latent: Latent, action: jax.Array, keys: jax.Array | None
    ) -> Latent:
        """Open-loop prior latents [T, B] from latent[B] under action[T, B, A]."""
        xs = {"action": action}
        if keys is not None:
            xs["keys"] = keys

        def step(carry: Latent, x: dict):
            nxt = self.img_step(params, carry, x["action"], x.get("keys"))
            return nxt, nxt

        _, latents = jax.lax.scan(step, latent, xs, unroll=self.config.scan_unroll)
        return latents

    def reward_mean(self, params: dict, latent: Latent) -> jax.Array:
        """Mean reward prediction f32[...] at latents [...]."""
        logits = networks.apply(
            self._head(self._wm.bins, True), params["reward"], self.features(latent)
        )
        return dists.twohot_mean(logits, self.bins)

    def cost_mean(self, params: dict, latent: Latent) -> jax.Array:
        """Mean cost prediction f32[...] at latents [...] (the shield sums these)."""
        logits = networks.apply(
            self._head(self._wm.bins, True), params["cost"], self.features(latent)
        )
        return dists.twohot_mean(logits, self.bins)

    def cont_prob(self, params: dict, latent: Latent) -> jax.Array:
        """Probability f32[...] that the episode continues after latents [...]."""
        logits = networks.apply(self._head(1, False), params["cont"], self.features(latent))
        return jax.nn.sigmoid(logits[..., 0])

    def decode(self, params: dict, latent: Latent) -> jax.Array:
        """Reconstructed image f32[..., S, S, 3] in [0, 1]."""
        mean = networks.apply(self.decoder, params["decoder"], self.features(latent))
        return jnp.clip(mean + 0.5, 0.0, 1.0)

    def loss(
        self, params: dict, batch: dict, keys: jax.Array
    ) -> tuple[jax.Array, tuple[dict, Latent]]:
        """World-model loss f32[] on batch [T, B]; aux: (metrics, posterior latents [T, B])."""
        wm = self._wm
        embed = self.encode(params, batch["image"])
        out = self.observe(params, embed, batch["action"], batch["is_first"], keys)
        feat = self.features(out.posterior)

        recon = networks.apply(self.decoder, params["decoder"], feat)
        target = batch["image"].astype(jnp.float32) / 255.0 - 0.5
        image_loss = jnp.sum((recon - target) ** 2, axis=(-3, -2, -1))

        head = self._head(wm.bins, True)
        reward_logits = networks.apply(head, params["reward"], feat)
        cost_logits = networks.apply(head, params["cost"], feat)
        reward_target = wm.reward_multiplier * batch["reward"]
        reward_loss = -dists.twohot_log_prob(reward_logits, reward_target, self.bins)
        cost_loss = -dists.twohot_log_prob(cost_logits, batch["cost"], self.bins)
        cont_logits = networks.apply(self._head(1, False), params["cont"], feat)[..., 0]
        cont_target = 1.0 - batch["is_terminal"].astype(jnp.float32)
        cont_loss = -dists.bernoulli_log_prob(cont_logits, cont_target)

        sg = jax.lax.stop_gradient
        post, prior = out.post_log_probs, out.prior_log_probs
        dyn = dists.latent_dist(sg(post)).kl_divergence(dists.latent_dist(prior))
        rep = dists.latent_dist(post).kl_divergence(dists.latent_dist(sg(prior)))
        # Free bits per (t, b) after summing over the groups, as DreamerV3.
        dyn_loss = jnp.maximum(dyn, wm.free_nats)
        rep_loss = jnp.maximum(rep, wm.free_nats)

        total = (
            image_loss
            + wm.reward_scale * reward_loss
            + wm.cost_scale * cost_loss
            + cont_loss
            + wm.kl_dyn * dyn_loss
            + wm.kl_rep * rep_loss
        )
        metrics = {
            "wm/loss": total.mean(),
            "wm/loss/image": image_loss.mean(),
            "wm/loss/reward": reward_loss.mean(),
            "wm/loss/cost": cost_loss.mean(),
            "wm/loss/cont": cont_loss.mean(),
            "wm/loss/dyn": dyn_loss.mean(),
            "wm/loss/rep": rep_loss.mean(),
            "wm/kl": dyn.mean(),
            "wm/post_entropy": dists.latent_dist(post).entropy().mean(),
            "wm/prior_entropy": dists.latent_dist(prior).entropy().mean(),
            "wm/cost_pred": dists.twohot_mean(cost_logits, self.bins).mean(),
            "wm/cost_target": batch["cost"].astype(jnp.float32).mean(),
        }
        return total.mean(), (metrics, out.posterior)
