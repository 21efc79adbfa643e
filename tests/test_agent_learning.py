"""Learning happens: the discriminator separates two actors, the safe actor cuts a known cost,
every imitation variant trains without NaN, and bf16 compute runs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import Agent, Latent
from nightmare_jax import discriminator as disc_lib
from nightmare_jax.behaviour import Behaviour, Dynamics
from nightmare_jax.config import BehaviourConfig, DiscriminatorConfig
from nightmare_jax.testing import (
    all_finite,
    max_change,
    synthetic_batch,
    tiny_config,
    train_safe_actor,
)


def _random_posterior(config, key, T=8, B=2) -> Latent:
    wm = config.world_model
    k_deter, k_stoch = jax.random.split(key)
    stoch = jax.nn.one_hot(jax.random.randint(k_stoch, (T, B, wm.stoch), 0, wm.classes), wm.classes)
    return Latent(jnp.tanh(jax.random.normal(k_deter, (T, B, wm.deter))), stoch)


def _fixed_actor(params: dict, mean: float) -> dict:
    """An actor that ignores the state: action mean tanh(mean), std ≈ 0.14."""
    out = max(params, key=lambda name: int(name.split("_")[-1]))
    half = params[out]["bias"].shape[0] // 2
    bias = jnp.concatenate([jnp.full(half, mean), jnp.full(half, -5.0)])
    return dict(params, **{out: {"kernel": jnp.zeros_like(params[out]["kernel"]), "bias": bias}})


def test_discriminator_separates_two_fixed_actors():
    config = tiny_config(discriminator=DiscriminatorConfig(units=16, layers=1, lr=3e-3))
    agent = Agent(config)
    state = jax.jit(agent.init)(jax.random.key(0))
    control = state.control_actor.replace(params=_fixed_actor(state.control_actor.params, 0.5))
    safe = state.safe_actor.replace(params=_fixed_actor(state.safe_actor.params, -0.5))
    state = state.replace(control_actor=control, safe_actor=safe)
    posterior = _random_posterior(config, jax.random.key(1))
    update = jax.jit(agent.update_discriminator)

    state, first = update(state, posterior, jax.random.key(2))
    for i in range(150):
        state, metrics = update(state, posterior, jax.random.key(3 + i))
    assert float(first["disc/loss"]) > 0.6
    assert float(metrics["disc/loss"]) < 0.25
    assert float(metrics["disc/accuracy"]) > 0.95
    assert float(metrics["disc/control_prob"]) > 0.8 > 0.2 > float(metrics["disc/safe_prob"])


def test_safe_actor_cost_return_falls_under_large_lambda():
    # Toy world model: the latent is a position x, an action moves it, cost = sigmoid(3x) is known.
    dynamics = Dynamics(
        step=lambda x, a, k: x + 0.5 * a[..., :1],
        features=lambda x: x,
        reward=lambda x: jnp.zeros(x.shape[:-1]),
        cost=lambda x: jax.nn.sigmoid(3.0 * x[..., 0]),
        cont=lambda x: jnp.ones(x.shape[:-1]),
    )
    behaviour = Behaviour(BehaviourConfig(units=16, layers=1, horizon=3), 2, 255)
    params = behaviour.init_actor(jax.random.key(0), 1)
    slow_critic = behaviour.init_critic(jax.random.key(1), 1)
    disc = disc_lib.Discriminator(DiscriminatorConfig(units=16, layers=1))
    # A random discriminator: its bounded bonus must not outweigh λ_p·C^λ for large λ_p.
    imitation = disc_lib.discriminator_penalty(disc, disc.init(jax.random.key(2), 1, 2))
    starts = jax.random.uniform(jax.random.key(3), (64, 1), minval=-1, maxval=1)
    params, first, metrics = train_safe_actor(
        behaviour, params, 61, dynamics=dynamics, slow_critic=slow_critic,
        multiplier=jnp.float32(10.0), imitation=imitation, start=starts,
    )  # fmt: skip
    assert float(metrics["safe/cost_return"]) < 0.6 * float(first["safe/cost_return"])
    # It learned to move away from the costly side: mean first action pushes x down.
    action = behaviour.actor_dist(params, starts).mode()
    assert float(action[:, 0].mean()) < -0.5


# "discriminator" (the default) trains through the full train_step in test_agent_train.py.
@pytest.mark.parametrize(
    "imitation", ["kl", *(pytest.param(v, marks=pytest.mark.slow) for v in ("logprob", "none"))]
)
def test_imitation_variant_trains_without_nan(imitation):
    config = tiny_config(imitation=imitation)
    agent = Agent(config)
    state = jax.jit(agent.init)(jax.random.key(0))
    posterior = _random_posterior(config, jax.random.key(1))
    update = jax.jit(agent.update_safe)
    new = state
    for i in range(3):
        new, metrics = update(new, posterior, jax.random.key(3 + i))
    bad = {k: float(v) for k, v in metrics.items() if not np.isfinite(float(v))}
    assert not bad, bad
    assert all_finite(new.safe_actor.params) and all_finite(new.cost_critic.params)
    assert max_change(new.safe_actor.params, state.safe_actor.params) > 0
    if imitation == "none":
        assert float(metrics["safe/imitation"]) == 0.0


@pytest.mark.slow
def test_replay_critic_pulls_the_cost_critic_to_real_costs():
    # Replay where every step costs 1: with the replay value loss on, the cost critic's value at
    # the batch's posterior states must rise well above 0, where the untrained world model's
    # imagination alone leaves it (it imagines almost no cost: with replay_critic=0 the same 40
    # updates end at |value| < 1e-6).
    behaviour = BehaviourConfig(units=16, layers=1, horizon=3, critic_lr=3e-3, replay_critic=1.0)
    config = tiny_config(behaviour=behaviour)
    agent = Agent(config)
    state = jax.jit(agent.init)(jax.random.key(0))
    batch = dict(synthetic_batch(config, jax.random.key(1)))
    batch["cost"] = jnp.ones_like(batch["cost"])
    posterior = _random_posterior(config, jax.random.key(2))
    update = jax.jit(agent.update_safe)
    for i in range(40):
        state, metrics = update(state, posterior, jax.random.key(3 + i), batch)
    features = agent.world_model.features(posterior)
    value = float(agent.behaviour.critic_mean(state.cost_critic.params, features).mean())
    assert float(metrics["cost_critic/replay_value"]) > 1.0  # at least the next step's cost
    assert value > 0.5, value
    assert abs(float(metrics["safe/imag_cost"])) < 0.2  # imagination alone would not get there
    # replay_critics picks the critics (traced only, not compiled).
    for which, cost_on, reward_on in (("cost", True, False), ("reward", False, True)):
        b = dataclasses.replace(behaviour, replay_critics=which)
        other = Agent(tiny_config(behaviour=b))
        key = jax.random.key(0)
        _, safe = jax.eval_shape(other.update_safe, state, posterior, key, batch)
        _, control = jax.eval_shape(other.update_control, state, posterior, key, batch)
        assert ("cost_critic/replay_loss" in safe) == cost_on
        assert ("reward_critic/replay_loss" in control) == reward_on
    with pytest.raises(ValueError, match="replay_critics"):
        BehaviourConfig(replay_critics="safe")


def test_bfloat16_compute():
    config = tiny_config(compute_dtype="bfloat16")
    agent = Agent(config)
    state = jax.jit(agent.init)(jax.random.key(0))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(state.world_model.params))
    batch = synthetic_batch(config, jax.random.key(1))
    _, metrics = jax.eval_shape(agent.train_step, state, batch, jax.random.key(2))
    assert all(v.dtype == jnp.float32 for v in metrics.values())
    update = jax.jit(agent.update_world_model)
    s, _, first = update(state, batch, jax.random.key(3))
    for i in range(3):
        s, _, metrics = update(s, batch, jax.random.key(4 + i))
    assert all_finite(metrics) and all_finite(s.world_model.params)
    assert float(metrics["wm/loss"]) < float(first["wm/loss"])
    # Sanity: the config field really reached the networks.
    assert dataclasses.replace(config).compute_dtype == "bfloat16"
    assert agent.world_model.encoder.dtype == jnp.bfloat16
