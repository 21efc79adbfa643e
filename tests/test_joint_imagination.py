"""behaviour.joint_imagination: one imagination scan for both actors gives what two scans give.

`Agent.update_behaviour` runs once with the flag off and once with it on (each jitted once, shared
by the module) from the same state, posterior, batch and keys; every leaf of the new state and
every metric must agree. The state is jittered away from its init (the reward, cost and critic
heads start at zero) so that every term of both losses is live.
"""

import dataclasses

import jax
import numpy as np
import pytest

from nightmare_jax import Agent, Latent
from nightmare_jax.config import LagrangeConfig
from nightmare_jax.testing import assert_trees_close, max_change, synthetic_batch, tiny_config


def _config(joint: bool, imitation: str = "discriminator"):
    base = tiny_config(imitation=imitation, lagrange=LagrangeConfig(initial=1.0))
    behaviour = dataclasses.replace(
        base.behaviour,
        joint_imagination=joint,
        replay_critic=0.3,  # the replay targets of both critics run too
        return_norm_floor=1e-3,  # the return scale comes from the percentiles, not the floor
    )
    world_model = dataclasses.replace(base.world_model, reward_multiplier=2.0)
    return dataclasses.replace(base, behaviour=behaviour, world_model=world_model)


def _jitter(tree, key, scale: float):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(key, len(leaves))
    noisy = [
        x + scale * jax.random.normal(k, x.shape, x.dtype)
        for x, k in zip(leaves, keys, strict=True)
    ]
    return jax.tree.unflatten(treedef, noisy)


@pytest.fixture(scope="module")
def inputs():
    agent = Agent(_config(False))
    k_wm, k_reward, k_cost, k_batch, k_post, k_update = jax.random.split(jax.random.key(1), 6)

    # One jitted program (eagerly, the init and the jitter compile one program per op).
    @jax.jit
    def jittered_init(key):
        state = agent.init(key)
        return state.replace(
            world_model=state.world_model.replace(
                params=_jitter(state.world_model.params, k_wm, 0.1)
            ),
            reward_critic=state.reward_critic.replace(
                slow_params=_jitter(state.reward_critic.slow_params, k_reward, 0.1)
            ),
            cost_critic=state.cost_critic.replace(
                slow_params=_jitter(state.cost_critic.slow_params, k_cost, 0.1)
            ),
        )

    state = jittered_init(jax.random.key(0))
    batch = jax.jit(synthetic_batch, static_argnums=0)(agent.config, k_batch)
    observe = jax.jit(agent.observe)
    posterior = observe(state, batch["image"], batch["action"], batch["is_first"], k_post)
    keys = tuple(jax.random.split(k_update, 3))
    return state, posterior, batch, keys


@pytest.fixture(scope="module")
def results(inputs):
    """{joint_imagination: (new state, metrics)}, each path compiled once."""
    out = {}
    for joint in (False, True):
        out[joint] = jax.jit(Agent(_config(joint)).update_behaviour)(*inputs)
    return out


def test_joint_matches_two_scans(inputs, results):
    state = inputs[0]
    (sequential, metrics), (joint, joint_metrics) = results[False], results[True]
    assert jax.tree.structure(joint) == jax.tree.structure(sequential)
    assert_trees_close(joint, sequential, rtol=1e-5, atol=1e-5)
    assert sorted(joint_metrics) == sorted(metrics)
    for name in metrics:
        np.testing.assert_allclose(joint_metrics[name], metrics[name], rtol=1e-5, atol=1e-5,
                                   err_msg=name)  # fmt: skip
    # The update did something, far beyond the tolerance, in every part it updates.
    for part in ("control_actor", "safe_actor", "reward_critic", "cost_critic", "discriminator"):
        assert max_change(getattr(sequential, part), getattr(state, part)) > 1e-4, part
    assert max_change(sequential.return_norm, state.return_norm) > 1e-4
    assert float(sequential.lagrange.multiplier) != float(state.lagrange.multiplier)
    # Both losses carry signal: live returns, a live imitation term, non-vanishing gradients.
    assert float(metrics["control/return_scale"]) > 1e-3
    assert abs(float(metrics["safe/cost_return"])) > 1e-3
    assert abs(float(metrics["safe/imitation"])) > 1e-3
    assert float(metrics["control/grad_norm"]) > 1e-3
    assert float(metrics["safe/grad_norm"]) > 1e-3
    assert "reward_critic/replay_loss" in metrics and "cost_critic/replay_loss" in metrics


def _scan_lengths(jaxpr) -> list[int]:
    """Lengths of every scan in a jaxpr, nested ones included."""
    lengths = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            lengths.append(eqn.params["length"])
        for value in eqn.params.values():
            for sub in value if isinstance(value, tuple | list) else (value,):
                sub = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr's Jaxpr
                if hasattr(sub, "eqns"):
                    lengths.extend(_scan_lengths(sub))
    return lengths


@pytest.mark.slow
def test_joint_runs_fewer_horizon_scans(inputs):
    """The flag really removes a scan: fewer H-step scans (forward and backward) in the trace."""
    horizon = _config(True).behaviour.horizon
    counts = {}
    for joint in (False, True):
        jaxpr = jax.make_jaxpr(Agent(_config(joint)).update_behaviour)(*inputs)
        counts[joint] = _scan_lengths(jaxpr.jaxpr).count(horizon)
    assert counts[True] < counts[False], counts


@pytest.mark.slow
def test_joint_on_a_device_axis_matches_one_device(inputs, results):
    """Agent(config, "devices") under a 2-way named axis (vmap: all_gather of the control return
    percentiles, pmean of the gradients) on the split posterior and batch gives the one-device
    flag-off result on every device."""
    state, posterior, batch, keys = inputs
    agent = Agent(_config(True), "devices")
    split_posterior = Latent(**Agent.split_batch(posterior._asdict(), 2))
    update = jax.vmap(agent.update_behaviour, (None, 0, 0, None), axis_name="devices")
    new, metrics = jax.jit(update)(state, split_posterior, Agent.split_batch(batch, 2), keys)
    want, want_metrics = results[False]
    for device in range(2):
        got = jax.tree.map(lambda x, d=device: x[d], new)
        assert_trees_close(got, want, rtol=1e-4, atol=2e-5)
        for name in ("control/return_scale", "control/grad_norm", "safe/grad_norm"):
            np.testing.assert_allclose(metrics[name][device], want_metrics[name], rtol=1e-4,
                                       atol=1e-5, err_msg=name)  # fmt: skip


@pytest.mark.parametrize("imitation", ["kl", "logprob"])
def test_joint_refuses_imitation_that_reads_the_updated_control_actor(imitation):
    with pytest.raises(ValueError, match=rf"joint_imagination.*imitation='{imitation}'.*after"):
        Agent(_config(True, imitation))
    Agent(_config(False, imitation))  # fine without the flag


@pytest.mark.parametrize("imitation", ["discriminator", "none"])
def test_joint_accepts_imitation_that_does_not(imitation):
    Agent(_config(True, imitation))


def test_cli_names_the_joint_imagination_conflict():
    from experiments import config as config_lib

    overrides = ["env=point_circle1", "preset=debug", "agent.behaviour.joint_imagination=true"]
    with pytest.raises(config_lib.ConfigError, match="joint_imagination.*imitation='kl'"):
        config_lib.compose([*overrides, "agent.imitation=kl"])
    assert config_lib.compose(overrides).agent.behaviour.joint_imagination
