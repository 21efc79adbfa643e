"""agent.behaviour.unroll: the imagination scan's own unroll (0: agent.scan_unroll's)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import Agent
from nightmare_jax.behaviour import Dynamics, imagine
from nightmare_jax.config import BehaviourConfig
from nightmare_jax.testing import tiny_config

# Toy world model with a nonlinear, noisy step, so that every step's keys and values matter.
DYNAMICS = Dynamics(
    step=lambda x, a, k: jnp.tanh(x + a) + 0.1 * jax.vmap(jax.random.normal)(k)[:, None],
    features=lambda x: x,
    reward=lambda x: x[..., 0],
    cost=lambda x: jnp.zeros(x.shape[:-1]),
    cont=lambda x: jnp.ones(x.shape[:-1]),
)


def test_an_unrolled_imagination_gives_the_same_rollout():
    policy = lambda f, k: jnp.sin(2 * f) + 0.1 * jax.vmap(jax.random.normal)(k)[:, None]
    start = jax.random.uniform(jax.random.key(0), (8, 1))
    keys = jax.random.split(jax.random.key(1), 8)

    def roll(unroll, remat=False):
        return jax.jit(lambda s, k: imagine(DYNAMICS, policy, s, k, 15, unroll, remat))(start, keys)

    want = roll(1)
    for unroll, remat in ((15, False), (4, True)):  # full, and a partial one with remat
        got = roll(unroll, remat)
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-6)


def test_the_agent_takes_the_imagination_unroll_from_the_behaviour_config():
    base = tiny_config(scan_unroll=2)
    assert Agent(base).behaviour.unroll == 2  # 0: the agent's scan_unroll
    own = dataclasses.replace(base.behaviour, unroll=3)
    assert Agent(dataclasses.replace(base, behaviour=own)).behaviour.unroll == 3
    with pytest.raises(ValueError, match="unroll"):
        BehaviourConfig(unroll=-1)
