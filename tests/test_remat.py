"""world_model.remat and behaviour.remat: the same updates with less scratch memory.

Each update is compiled once per setting (both flags off, both on) from the same state, batch,
posterior and keys. The flags only choose what the backward pass keeps and what it recomputes,
so every leaf of the new state and every metric must agree, while the compiled programs' scratch
memory (XLA's own buffer assignment, `memory_analysis()`) must shrink.
"""

import dataclasses

import jax
import numpy as np
import pytest

from nightmare_jax import Agent
from nightmare_jax.config import LagrangeConfig
from nightmare_jax.testing import synthetic_batch, tiny_config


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
    """{remat: {part: (compiled program, its output)}} from the same inputs."""
    agent = Agent(_config(False))
    state = agent.init(jax.random.key(0))
    batch = synthetic_batch(agent.config, jax.random.key(1))
    key = jax.random.key(2)
    keys = tuple(jax.random.split(jax.random.key(3), 3))
    out = {}
    for remat in (False, True):
        agent = Agent(_config(remat))
        wm = jax.jit(agent.update_world_model).lower(state, batch, key).compile()
        wm_out = wm(state, batch, key)
        posterior = wm_out[1]
        beh = jax.jit(agent.update_behaviour).lower(state, posterior, batch, keys).compile()
        out[remat] = {
            "world_model": (wm, wm_out),
            "behaviour": (beh, beh(state, posterior, batch, keys)),
        }
    return state, out


def _assert_trees_close(got, want):
    paths = jax.tree_util.tree_flatten_with_path(want)[0]
    got_leaves = jax.tree.leaves(got)
    assert len(got_leaves) == len(paths)
    for (path, w), g in zip(paths, got_leaves, strict=True):
        np.testing.assert_allclose(
            np.asarray(g), np.asarray(w), rtol=1e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path)
        )


def _max_change(new, old) -> float:
    return max(jax.tree.leaves(jax.tree.map(lambda a, b: float(np.max(np.abs(a - b))), new, old)))


def test_init_is_the_same_parameters():
    """The rematted networks have the parameters of the plain ones (checkpoints load either way)."""
    plain = Agent(_config(False)).init(jax.random.key(0))
    remat = Agent(_config(True)).init(jax.random.key(0))
    assert jax.tree.structure(remat) == jax.tree.structure(plain)
    _assert_trees_close(remat, plain)


@pytest.mark.parametrize("part", ["world_model", "behaviour"])
def test_same_update(compiled, part):
    state, out = compiled
    want, got = out[False][part][1], out[True][part][1]
    _assert_trees_close(got, want)
    new_state = want[0]
    # The update moved the parameters far beyond the tolerance.
    if part == "world_model":
        # (Adam's first step moves a parameter by at most ≈ lr = 1e-4.)
        assert _max_change(new_state.world_model.params, state.world_model.params) > 5e-5
    else:
        for name in ("control_actor", "safe_actor", "reward_critic", "cost_critic"):
            assert _max_change(getattr(new_state, name), getattr(state, name)) > 1e-4, name


@pytest.mark.parametrize("part", ["world_model", "behaviour"])
def test_less_scratch_memory(compiled, part):
    _, out = compiled
    plain = out[False][part][0].memory_analysis().temp_size_in_bytes
    remat = out[True][part][0].memory_analysis().temp_size_in_bytes
    assert remat < plain, (remat, plain)
