"""behaviour.safe_control_starts: part of the safe actor's starts come from control rollouts."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import Agent
from nightmare_jax.config import BehaviourConfig
from nightmare_jax.testing import max_change, synthetic_batch, tiny_config


def _agent(fraction: float) -> Agent:
    base = tiny_config()
    behaviour = dataclasses.replace(base.behaviour, safe_control_starts=fraction)
    return Agent(dataclasses.replace(base, behaviour=behaviour))


@pytest.fixture(scope="module")
def setup():
    agent = _agent(0.5)
    state = agent.init(jax.random.key(0))
    batch = synthetic_batch(agent.config, jax.random.key(1))
    posterior = jax.jit(agent.observe)(
        state, batch["image"], batch["action"], batch["is_first"], jax.random.key(2)
    )
    return agent, state, batch, posterior


@pytest.mark.slow
def test_half_the_rows_move_to_where_the_control_actor_leads(setup):
    agent, state, _, posterior = setup
    starts, keys = agent._starts(posterior, jax.random.key(3))
    led = jax.jit(agent._control_led_starts)(state, starts, keys)
    m = keys.shape[0]  # T·B = 16
    changed = np.asarray(jnp.any(led.deter != starts.deter, axis=-1))
    rows = (np.arange(m // 2) * m) // (m // 2)  # every other row
    assert changed[rows].all() and not np.delete(changed, rows).any()
    # A replaced row is the latent at a step 1..H of the control actor's rollout from that row.
    from nightmare_jax.keys import split_keys

    rollout_keys, step_keys = split_keys(keys[rows], 2)
    traj = agent.behaviour.rollout(
        state.control_actor.params,
        agent._dynamics(state.world_model.params),
        jax.tree.map(lambda x: x[rows], starts),
        rollout_keys,
    )
    steps = np.asarray(jax.vmap(lambda k: jax.random.randint(k, (), 1, 4))(step_keys))
    assert steps.min() >= 1 and steps.max() <= agent.config.behaviour.horizon
    np.testing.assert_allclose(
        led.deter[rows], traj.latents.deter[steps, np.arange(len(rows))], atol=1e-5
    )


@pytest.mark.slow
def test_update_runs_and_differs_from_replay_starts(setup):
    agent, state, batch, posterior = setup
    plain = _agent(0.0)
    key = jax.random.key(4)
    new, metrics = jax.jit(agent.update_safe)(state, posterior, key, batch)
    old, _ = jax.jit(plain.update_safe)(state, posterior, key, batch)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert max_change(new.safe_actor.params, old.safe_actor.params) > 0  # another gradient


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="safe_control_starts must be in"):
        BehaviourConfig(safe_control_starts=1.5)
    with pytest.raises(ValueError, match="joint_imagination"):
        BehaviourConfig(safe_control_starts=0.5, joint_imagination=True)
