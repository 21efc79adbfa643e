"""bench_lookahead's dispatch-free rows time the same decisions as its per-call `scan` row.

Tiny model (nightmare_jax.testing.tiny_config), N = 2, H = 2: `scan_params_only` passes fewer
arrays but must act exactly like `scan` on the full state; `scan_in_loop`'s first decision must be
`scan`'s for the same key, and its later decisions must differ (no decision is hoisted).
"""

import jax
import numpy as np

from experiments import bench_lookahead as bl
from nightmare_jax import Agent
from nightmare_jax.testing import tiny_config


def test_params_only_and_in_loop_decisions_match_scan():
    agent = bl.with_horizon(Agent(tiny_config()), 2)
    key = jax.random.PRNGKey(0)
    state = jax.jit(agent.init)(key)
    slim = bl.params_only(state)
    assert len(jax.tree.leaves(slim)) < len(jax.tree.leaves(state)) // 2
    latent = bl.random_latent(agent, state, 2, key)
    decide = bl.scan_decision(agent)
    action, use_safe = decide(state, latent, key)
    slim_action, slim_safe = decide(slim, latent, key)
    np.testing.assert_array_equal(action, slim_action)
    np.testing.assert_array_equal(use_safe, slim_safe)

    actions = bl.in_loop_decision(agent, 3)(slim, latent, key)
    assert actions.shape == (3, 2, agent.config.action_size)
    first, _ = decide(slim, latent, jax.random.split(key, 3)[0])
    np.testing.assert_allclose(actions[0], first, rtol=1e-6, atol=1e-6)
    assert not np.allclose(actions[1], actions[2])  # each decision drew its own samples
