"""The train-ratio schedule (`early_train_ratio` until `early_steps`, then `train_ratio`): the
spec's arithmetic, and the loop's update guard driven by a stub agent (no env, no real agent, so
it compiles in seconds)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import config as config_lib
from experiments import loop as loop_lib
from experiments import replay as replay_lib
from nightmare_jax import lagrange

PAPER = ["env=point_circle1", "preset=default"]  # 32 envs × repeat 2, batch 64 × 64


def test_constant_ratio_spec_is_unchanged():
    spec = loop_lib.make_spec(config_lib.compose(PAPER), 1)
    assert not spec.scheduled and (spec.collect, spec.updates) == (1, 1)
    assert spec.train_ratio == 64
    half = loop_lib.make_spec(config_lib.compose([*PAPER, "train_ratio=32"]), 1)
    assert (half.collect, half.updates, half.train_ratio) == (2, 1, 32)


def test_scheduled_spec_counts_updates_from_the_ratios():
    cfg = config_lib.compose([*PAPER, "early_train_ratio=128", "early_steps=100000"])
    spec = loop_lib.make_spec(cfg, 1)
    assert spec.scheduled and (spec.collect, spec.updates) == (1, 2)  # 128 × 64 / 4096 = 2
    assert "128 until env step 100000, then 64" in spec.describe()
    due = lambda s: float(spec.updates_due(jnp.int32(s)))
    per_update = 64 * 64
    assert due(4_992) == 0 and due(5_000) == 0  # nothing before prefill ends
    assert due(5_056) == np.floor(128 * 56 / per_update)
    assert due(100_000) == np.floor(128 * 95_000 / per_update)
    assert due(1_000_000) == np.floor((128 * 95_000 + 64 * 900_000) / per_update)
    # A lower late ratio: the faster (early) one sets the updates per lockstep step.
    late = loop_lib.make_spec(
        config_lib.compose(
            [*PAPER, "train_ratio=32", "early_train_ratio=128", "early_steps=100000"]
        ),
        1,
    )
    assert (late.updates, late.train_ratio) == (2, 32)
    total = np.floor((128 * 95_000 + 32 * 900_000) / per_update)
    assert float(late.updates_due(jnp.int32(1_000_000))) == total


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["early_train_ratio=128", "early_steps=4000"], "early_steps: must exceed prefill"),
        (["early_train_ratio=-1"], "early_train_ratio: must be >= 0"),
        (["early_train_ratio=8", "early_steps=9000", "train_ratio=0"], "needs train_ratio > 0"),
    ],
)
def test_bad_schedule_is_refused_by_name(overrides, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        config_lib.compose([*PAPER, *overrides])


class _StubAgent:
    """Counts its updates in agent_state; stands in for nightmare_jax.Agent in `_train_step`."""

    def train_step(self, agent_state, batch, key):
        return agent_state + 1, {"stub/loss": jnp.float32(1.0)}


def test_loop_does_the_updates_the_schedule_calls_for():
    # Small shapes: 2 envs × repeat 2 = 4 env steps per lockstep step, batch 2 × 4 = 8 replayed
    # steps per update; ratio 6 early (3 updates per lockstep step), 1 late (one per 2 steps).
    spec = loop_lib.LoopSpec(
        mode="shield",
        num_devices=1,
        envs_per_device=2,
        action_size=2,
        action_repeat=2,
        episode_steps=250,
        collect=1,
        updates=3,
        iterations=1,
        batch_per_device=2,
        batch_length=4,
        prefill=8,
        early_ratio=6.0,
        early_steps=40,
        late_ratio=1.0,
    )
    replay = replay_lib.init(16, replay_lib.step_spec(2, 4, 2))
    step = {k: jnp.zeros(s.shape, s.dtype) for k, s in replay_lib.step_spec(2, 4, 2).items()}
    for _ in range(4):
        replay = replay_lib.add(replay, step)
    counters = loop_lib.Counters(
        env_steps=jnp.zeros((), jnp.int32),
        updates=jnp.zeros((), jnp.int32),
        episodes=jnp.zeros((), jnp.int32),
        train_cost=jnp.zeros((), jnp.float32),
    )
    state = loop_lib.LoopState(
        agent_state=jnp.zeros((), jnp.int32),
        env_state=None,
        policy_carry=None,
        replay=replay,
        cost_tracker=lagrange.CostTracker.init(2, 5),
        key=jax.random.key(0),
        counters=counters,
        prev_action=None,
        episode_return=None,
        episode_cost=None,
        episode_safe=None,
    )
    shapes = {"stub/loss": jax.ShapeDtypeStruct((), jnp.float32)}

    @jax.jit
    def iteration(state):
        # One lockstep step's env steps, then the spec's (guarded) updates, as make_epoch does.
        counters = state.counters.replace(env_steps=state.counters.env_steps + 4)
        state = state.replace(counters=counters)
        run = lambda s, x: loop_lib._train_step(_StubAgent(), spec, shapes, s, x)
        body = jax.vmap(lambda s: loop_lib._repeat(run, s, spec.updates), axis_name=loop_lib.AXIS)
        state, (_, ready) = body(jax.tree.map(lambda x: x[None], state))
        return jax.tree.map(lambda x: x[0], state), ready[0].sum()

    done = []
    for _ in range(30):  # env steps 4 … 120
        state, updated = iteration(state)
        steps = int(state.counters.env_steps)
        done.append(int(updated))
        # Exactly the schedule's total so far (it never lags by more than one iteration's worth).
        assert int(state.counters.updates) == int(spec.updates_due(jnp.int32(steps))), steps
        assert int(state.agent_state) == int(state.counters.updates)
    # Before prefill (env step 8) none; early 3 per lockstep step; late one every other step.
    assert done[:2] == [0, 0] and done[2:10] == [3] * 8
    assert sum(done[10:]) == 10 and set(done[10:]) == {0, 1}
