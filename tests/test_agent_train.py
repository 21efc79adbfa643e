"""train_step: structure, finiteness, no retrace, determinism, learning, bad input, pmap parity
(on the suite's two fake CPU devices).

One jitted train_step (tiny config) is compiled once per module and shared by every test here.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import Agent, AgentState
from nightmare_jax.testing import all_finite, synthetic_batch, tiny_config

REQUIRED_METRICS = (
    "wm/loss",
    "wm/loss/image",
    "wm/loss/reward",
    "wm/loss/cost",
    "wm/loss/cont",
    "wm/kl",
    "control/loss",
    "control/entropy",
    "reward_critic/loss",
    "safe/loss",
    "safe/cost_return",
    "cost_critic/loss",
    "disc/loss",
    "disc/accuracy",
    "lagrange/lambda",
    "lagrange/cost_estimate",
)


def config():
    # A faster world-model learning rate so that "the loss falls" shows within a few steps.
    import dataclasses

    base = tiny_config()
    return dataclasses.replace(base, world_model=dataclasses.replace(base.world_model, lr=1e-3))


@pytest.fixture(scope="module")
def agent():
    return Agent(config())


@pytest.fixture(scope="module")
def step(agent):
    # assert_max_traces guards every test in this module against retracing.
    return jax.jit(chex.assert_max_traces(agent.train_step, n=1))


@pytest.fixture(scope="module")
def state(agent):
    return jax.jit(agent.init)(jax.random.key(0))


@pytest.fixture(scope="module")
def batch(agent):
    return synthetic_batch(agent.config, jax.random.key(1))


def test_eval_shape(step, state, batch):
    # The jitted function's own eval_shape: its trace is reused by the calls that follow.
    new_state, metrics = step.eval_shape(state, batch, jax.random.key(2))
    assert isinstance(new_state, AgentState)
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    for new, old in zip(jax.tree.leaves(new_state), jax.tree.leaves(state), strict=True):
        assert (new.shape, new.dtype) == (old.shape, old.dtype)
    for name in REQUIRED_METRICS:
        assert name in metrics, name
    for name, value in metrics.items():
        assert value.shape == () and value.dtype == jnp.float32, name


def test_metrics_finite_and_no_retrace(step, state, batch):
    s = state
    for i in range(3):
        fresh = synthetic_batch(config(), jax.random.key(10 + i))  # new values, same shapes
        s, metrics = step(s, fresh, jax.random.key(i))
    assert int(s.step) == 3
    bad = {k: float(v) for k, v in metrics.items() if not np.isfinite(float(v))}
    assert not bad, bad
    assert all_finite(s)
    # λ rose: the batch's cost estimate (30) exceeds the budget (25).
    assert float(metrics["lagrange/lambda"]) > config().lagrange.initial


def test_deterministic(step, state, batch):
    _, m1 = step(state, batch, jax.random.key(5))
    _, m2 = step(state, batch, jax.random.key(5))
    for name in m1:
        assert float(m1[name]) == float(m2[name]), name


def test_world_model_loss_falls_on_fixed_batch(step, state, batch):
    s, first = step(state, batch, jax.random.key(0))
    for i in range(1, 25):
        s, metrics = step(s, batch, jax.random.key(i))
    assert float(metrics["wm/loss"]) < 0.7 * float(first["wm/loss"])
    assert float(metrics["wm/loss/image"]) < float(first["wm/loss/image"])
    assert float(metrics["wm/loss/cost"]) < float(first["wm/loss/cost"])


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("image", lambda b: b["image"].astype(jnp.float32), r"batch\['image'\].*uint8\[T, B, 16"),
        ("image", lambda b: b["image"][:, :, :8, :8], r"batch\['image'\].*uint8\[T, B, 16, 16"),
        ("image", lambda b: b["image"][0], r"batch\['image'\].*time-major"),
        ("action", lambda b: jnp.swapaxes(b["action"], 0, 1), r"batch\['action'\].*T=8, B=2"),
        ("action", lambda b: b["action"][..., :1], r"batch\['action'\].*\[T=8, B=2, 2\]"),
        ("cost", lambda b: b["cost"][:, :1], r"batch\['cost'\].*float\[T=8, B=2\]"),
        ("is_first", lambda b: b["is_first"].astype(jnp.float32), r"batch\['is_first'\].*bool"),
        ("cost_estimate", lambda b: jnp.zeros(3), r"batch\['cost_estimate'\].*scalar"),
    ],
)
def test_bad_batch_fails_at_trace_time(agent, state, batch, field, value, message):
    bad = dict(batch, **{field: value(batch)})
    with pytest.raises(ValueError, match=message):
        jax.eval_shape(agent.train_step, state, bad, jax.random.key(0))


def test_missing_field_named(agent, state, batch):
    bad = {k: v for k, v in batch.items() if k != "is_terminal"}
    with pytest.raises(ValueError, match="is_terminal"):
        jax.eval_shape(agent.train_step, state, bad, jax.random.key(0))


def test_pmap_matches_single_device(agent, step, state, batch):
    """pmap_train_step on the suite's two fake CPU devices (conftest), half the batch each, with
    pmean'd gradients: both devices end with the same state, which equals the one-device step."""
    assert jax.device_count() == 2, jax.devices()
    pstep = agent.pmap_train_step()
    key = Agent.replicate(jax.random.key(7), 2)
    new, pmetrics = pstep(Agent.replicate(state, 2), Agent.split_batch(batch, 2), key)
    single, metrics = step(state, batch, jax.random.key(7))
    leaves = [np.asarray(x) for x in jax.tree.leaves(new)]
    # Both devices hold the same replicated state after the step.
    spread = max(float(np.max(np.abs(x[0] - x[1]))) for x in leaves if x.dtype.kind == "f")
    assert spread == 0.0
    for i, (got, leaf) in enumerate(zip(leaves, jax.tree.leaves(single), strict=True)):
        np.testing.assert_allclose(got[0], leaf, rtol=1e-4, atol=2e-5, err_msg=str(i))
    for name, value in metrics.items():
        np.testing.assert_allclose(
            np.asarray(pmetrics[name])[0], value, rtol=1e-4, atol=1e-5, err_msg=name
        )
