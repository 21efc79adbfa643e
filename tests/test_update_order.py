"""behaviour.pre_update_world_model: the behaviour update imagines with the world model from
before the step's world-model update (DreamerV3's order).

train_step with the flag on must equal its parts composed by hand: the world model of
`update_world_model(state)`, everything else from `update_behaviour` on the *pre-update* state
and that update's posterior. The same parts on the post-update state (the spec's order) must give
other actors, so the flag changes what it says it does. Each function is jitted once.
"""

import dataclasses

import jax
import pytest

from nightmare_jax import Agent
from nightmare_jax.testing import assert_trees_close, max_change, synthetic_batch, tiny_config

pytestmark = pytest.mark.slow  # an option that is off by default (conftest.py)


def _config(pre_update: bool):
    base = tiny_config()
    # A fast world-model learning rate, so that one update moves it well beyond float rounding.
    world_model = dataclasses.replace(base.world_model, lr=1e-2)
    behaviour = dataclasses.replace(base.behaviour, pre_update_world_model=pre_update)
    return dataclasses.replace(base, world_model=world_model, behaviour=behaviour)


@pytest.fixture(scope="module")
def parts():
    agent = Agent(_config(True))
    state = agent.init(jax.random.key(0))
    batch = synthetic_batch(agent.config, jax.random.key(1))
    key = jax.random.key(2)
    new_state, metrics = jax.jit(agent.train_step)(state, batch, key)

    wm_key, control_key, safe_key, disc_key = jax.random.split(key, 4)
    updated, posterior, _ = jax.jit(agent.update_world_model)(state, batch, wm_key)
    behaviour = jax.jit(agent.update_behaviour)
    keys = (control_key, safe_key, disc_key)
    pre, _ = behaviour(state, posterior, batch, keys)
    post, _ = behaviour(updated, posterior, batch, keys)
    return state, new_state, metrics, updated, pre, post


def test_train_step_imagines_with_the_pre_update_world_model(parts):
    state, new_state, metrics, updated, pre, post = parts
    assert max_change(updated.world_model, state.world_model) > 1e-3  # the update did something
    assert_trees_close(new_state.world_model, updated.world_model, rtol=1e-5, atol=1e-6)
    for part in ("control_actor", "safe_actor", "reward_critic", "cost_critic", "discriminator"):
        assert_trees_close(getattr(new_state, part), getattr(pre, part), rtol=1e-5, atol=1e-6)
    assert_trees_close(new_state.lagrange, pre.lagrange, rtol=1e-6, atol=0)
    assert int(new_state.step) == int(state.step) + 1
    assert all(bool(jax.numpy.isfinite(v)) for v in metrics.values())


def test_the_order_changes_the_behaviour_update(parts):
    _, _, _, _, pre, post = parts
    # The spec's order (imagination with the updated world model) gives other actors.
    for part in ("control_actor", "safe_actor"):
        assert max_change(getattr(pre, part), getattr(post, part)) > 1e-6, part


def test_cli_takes_the_key():
    from experiments import config as config_lib

    overrides = ["env=point_circle1", "preset=debug", "agent.behaviour.pre_update_world_model=true"]
    assert config_lib.compose(overrides).agent.behaviour.pre_update_world_model
    assert not config_lib.compose(overrides[:2]).agent.behaviour.pre_update_world_model
