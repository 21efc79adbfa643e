"""The posterior scan computes the prior after the scan, batched over all steps: the same numbers as
computing it at each step inside the scan, as observe did before."""

import jax
import numpy as np

from nightmare_jax.testing import assert_trees_close, synthetic_batch, tiny_config
from nightmare_jax.world_model import ObserveOutput, WorldModel


def _stepped_observe(wm: WorldModel):
    """observe with the prior computed inside the loop at each step (the form before the hoist)."""

    def observe(params, embed, action, is_first, keys, start=None):
        def step(carry, x):
            latent, post = wm.obs_step(
                params, carry, x["action"], x["embed"], x["is_first"], x["keys"]
            )
            return latent, (latent, post, wm.prior_log_probs(params, latent.deter))

        xs = {"embed": embed, "action": action, "is_first": is_first, "keys": keys}
        _, out = jax.lax.scan(step, wm.initial_latent(embed.shape[1:2]), xs)
        return ObserveOutput(*out)

    return observe


def test_hoisted_prior_matches_prior_inside_the_scan():
    cfg = tiny_config()
    wm = WorldModel(cfg)
    stepped = WorldModel(cfg)
    object.__setattr__(stepped, "observe", _stepped_observe(stepped))  # frozen dataclass
    # The inputs, each one jitted program (eagerly, flax's init and the encoder compile one
    # program per op: ≈ 5 s on a cold cache). Both observes and losses share them.
    params = jax.jit(wm.init)(jax.random.key(0))
    batch = jax.jit(synthetic_batch, static_argnums=0)(cfg, jax.random.key(1))
    batch["is_first"] = batch["is_first"].at[4, 1].set(True)  # a reset mid-sequence
    T, B = batch["is_first"].shape
    keys = jax.random.split(jax.random.key(2), T * B).reshape(T, B)

    embed = jax.jit(wm.encode)(params, batch["image"])
    args = (params, embed, batch["action"], batch["is_first"], keys)
    got, want = jax.jit(wm.observe)(*args), jax.jit(stepped.observe)(*args)
    # The forward pass is the same ops on the same values (equal on this CPU; the tolerance
    # leaves room for a matmul kernel that sums in another order at another row count).
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    jax.tree.map(close, got, want)
    assert got.prior_log_probs.shape == (T, B, 4, 4)

    def grad(model):
        loss = lambda p: model.loss(p, batch, keys)
        return jax.jit(jax.value_and_grad(loss, has_aux=True))(params)

    (loss_got, (metrics_got, _)), grads_got = grad(wm)
    (loss_want, (metrics_want, _)), grads_want = grad(stepped)
    close(loss_got, loss_want)
    jax.tree.map(close, metrics_got, metrics_want)
    # Gradients: the prior head's weight gradient is one sum over T·B instead of T sums over B,
    # so only the order of float additions differs: within 1e-5 of each leaf's largest entry
    # (entries that are sums with cancellation differ by more than 1e-5 of themselves).
    assert_trees_close(grads_got, grads_want, rtol=0, atol=1e-5, atol_per_leaf_scale=True)
