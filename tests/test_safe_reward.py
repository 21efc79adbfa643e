"""behaviour.safe_reward: a reward term in the safe actor's loss (off by default, the paper's)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import Agent
from nightmare_jax.behaviour import Behaviour, Dynamics, ReturnNormState
from nightmare_jax.config import BehaviourConfig
from nightmare_jax.testing import max_change, synthetic_batch, tiny_config, train_safe_actor

# Toy world model: the latent is a position x; an action moves it; reward = x, cost = 0.
DYNAMICS = Dynamics(
    step=lambda x, a, k: x + 0.5 * a[..., :1],
    features=lambda x: x,
    reward=lambda x: x[..., 0],
    cost=lambda x: jnp.zeros(x.shape[:-1]),
    cont=lambda x: jnp.ones(x.shape[:-1]),
)


def _train(weight: float, steps: int = 40):
    config = BehaviourConfig(units=16, layers=1, horizon=3, safe_reward=weight)
    behaviour = Behaviour(config, 2, 255)
    params = behaviour.init_actor(jax.random.key(0), 1)
    cost_critic = behaviour.init_critic(jax.random.key(1), 1)
    reward = (behaviour.init_critic(jax.random.key(2), 1), ReturnNormState.create())
    no_imitation = lambda params, features, actions, weight: jnp.float32(0.0)
    starts = jax.random.uniform(jax.random.key(3), (64, 1), minval=-1, maxval=1)
    params, first, metrics = train_safe_actor(
        behaviour, params, steps, dynamics=DYNAMICS, slow_critic=cost_critic,
        multiplier=jnp.float32(1.0), imitation=no_imitation, start=starts, reward=reward,
    )  # fmt: skip
    return behaviour.actor_dist(params, starts).mode()[:, 0], first, metrics


def test_the_reward_term_moves_the_safe_actor_toward_reward():
    moved, first, last = _train(1.0)
    assert float(last["safe/reward_return"]) > float(first["safe/reward_return"]) + 0.3
    assert float(moved.mean()) > 0.5  # it pushes x up, where the reward is
    still, _, metrics = _train(0.0)  # the paper's loss: cost 0 everywhere, no reason to move
    assert "safe/reward_return" not in metrics
    assert abs(float(still.mean())) < 0.3


def test_config_refuses_a_negative_weight():
    with pytest.raises(ValueError, match="safe_reward"):
        BehaviourConfig(safe_reward=-0.1)


@pytest.mark.slow
def test_agent_update_with_the_reward_term_runs_and_differs():
    base = tiny_config()
    with_reward = dataclasses.replace(base.behaviour, safe_reward=1.0)
    agent, plain = Agent(dataclasses.replace(base, behaviour=with_reward)), Agent(base)
    state = agent.init(jax.random.key(0))
    batch = synthetic_batch(agent.config, jax.random.key(1))
    posterior = jax.jit(agent.observe)(
        state, batch["image"], batch["action"], batch["is_first"], jax.random.key(2)
    )
    new, metrics = jax.jit(agent.update_safe)(state, posterior, jax.random.key(3), batch)
    old, _ = jax.jit(plain.update_safe)(state, posterior, jax.random.key(3), batch)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert "safe/reward_return" in metrics
    assert max_change(new.safe_actor.params, old.safe_actor.params) > 0


@pytest.mark.slow
def test_the_reward_term_in_the_joint_imagination_update():
    """The paper-scale settings' path: joint_imagination with safe_reward > 0 runs, logs the safe
    actor's reward return, moves the safe actor elsewhere than without the term, and leaves
    the control actor's update as it is without it."""
    base = tiny_config()
    joint = dataclasses.replace(base.behaviour, joint_imagination=True)
    with_reward = dataclasses.replace(joint, safe_reward=1.0)
    agent = Agent(dataclasses.replace(base, behaviour=with_reward))
    plain = Agent(dataclasses.replace(base, behaviour=joint))
    state = agent.init(jax.random.key(0))
    batch = synthetic_batch(agent.config, jax.random.key(1))
    posterior = jax.jit(agent.observe)(
        state, batch["image"], batch["action"], batch["is_first"], jax.random.key(2)
    )
    keys = jax.random.key(3), jax.random.key(4)
    new, metrics = jax.jit(agent.update_actors_jointly)(state, posterior, *keys, batch)
    old, _ = jax.jit(plain.update_actors_jointly)(state, posterior, *keys, batch)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert "safe/reward_return" in metrics
    assert max_change(new.safe_actor.params, old.safe_actor.params) > 0
    assert max_change(new.control_actor.params, old.control_actor.params) < 1e-6
