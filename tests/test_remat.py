"""world_model.remat and behaviour.remat: the same updates with less scratch memory.

Each part is compiled once per setting (both flags off, both on) from the same state, batch,
posterior and keys. The flags only choose what the backward pass keeps and what it recomputes,
so every leaf of the new state and every metric must agree, while the compiled programs' scratch
memory (XLA's own buffer assignment, `memory_analysis()`) must shrink.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import Agent, networks
from nightmare_jax.config import LagrangeConfig
from nightmare_jax.testing import assert_trees_close, max_change, synthetic_batch, tiny_config

pytestmark = pytest.mark.slow  # remat is off by default: the slow tier (conftest)
RTOL, ATOL = 1e-5, 1e-6  # remat changes only what is stored, not the arithmetic


def _config(remat: bool):
    base = tiny_config(lagrange=LagrangeConfig(initial=1.0), batch_size=4)
    return dataclasses.replace(
        base,
        world_model=dataclasses.replace(base.world_model, remat=remat),
        # joint imagination: the training candidate's rollout (both actors in one scan)
        behaviour=dataclasses.replace(base.behaviour, remat=remat, joint_imagination=True),
    )


@pytest.fixture(scope="module")
def compiled():
    """{remat: {part: (compiled program, its output)}} from the same inputs. The world model's
    part is its encoder and decoder (all that its flag changes): the gradient of a loss through
    both, on [T, B] inputs as the update has them; the behaviour part is the whole update."""
    agent = Agent(_config(False))
    state = agent.init(jax.random.key(0))
    batch = synthetic_batch(agent.config, jax.random.key(1))
    posterior = jax.jit(agent.observe)(
        state, batch["image"], batch["action"], batch["is_first"], jax.random.key(2)
    )
    features = agent.world_model.features(posterior)
    keys = tuple(jax.random.split(jax.random.key(3), 3))
    params = state.world_model.params
    out = {}
    for remat in (False, True):
        agent = Agent(_config(remat))
        wm = agent.world_model

        def loss(p, wm=wm):  # both networks, as the world-model loss calls them
            embed = networks.apply(wm.encoder, p["encoder"], batch["image"])
            recon = networks.apply(wm.decoder, p["decoder"], features)
            return jnp.mean(embed**2) + jnp.mean((recon - 0.1) ** 2)

        conv = jax.jit(jax.value_and_grad(loss)).lower(params).compile()
        beh = jax.jit(agent.update_behaviour).lower(state, posterior, batch, keys).compile()
        out[remat] = {
            "world_model": (conv, conv(params)),
            "behaviour": (beh, beh(state, posterior, batch, keys)),
        }
    return state, out


def test_init_is_the_same_parameters_and_the_flags_pick_the_rematted_networks():
    """The rematted networks have the parameters of the plain ones (checkpoints load either way)."""
    plain = Agent(_config(False)).init(jax.random.key(0))
    remat = Agent(_config(True)).init(jax.random.key(0))
    assert jax.tree.structure(remat) == jax.tree.structure(plain)
    assert_trees_close(remat, plain, RTOL, ATOL)
    wm = Agent(_config(True)).world_model
    assert isinstance(wm.encoder, networks.RematEncoder)
    assert isinstance(wm.decoder, networks.RematDecoder)
    assert not isinstance(Agent(_config(False)).world_model.decoder, networks.RematDecoder)


def test_same_gradients_through_the_conv_nets(compiled):
    _, out = compiled
    (value, grads), (remat_value, remat_grads) = (out[r]["world_model"][1] for r in (False, True))
    np.testing.assert_allclose(remat_value, value, rtol=1e-6)
    assert_trees_close(remat_grads, grads, RTOL, ATOL)
    for name in ("encoder", "decoder"):  # every gradient is live, far beyond the tolerance
        assert max(float(np.max(np.abs(g))) for g in jax.tree.leaves(grads[name])) > 1e-3, name


def test_same_behaviour_update(compiled):
    state, out = compiled
    want, got = out[False]["behaviour"][1], out[True]["behaviour"][1]
    assert_trees_close(got, want, RTOL, ATOL)
    for name in ("control_actor", "safe_actor", "reward_critic", "cost_critic"):
        assert max_change(getattr(want[0], name), getattr(state, name)) > 1e-4, name


@pytest.mark.parametrize("part", ["world_model", "behaviour"])
def test_less_scratch_memory(compiled, part):
    _, out = compiled
    plain = out[False][part][0].memory_analysis().temp_size_in_bytes
    remat = out[True][part][0].memory_analysis().temp_size_in_bytes
    assert remat < plain, (remat, plain)
