"""act and the shield: structure, Alg. 1 switch at the threshold, scan == Python loop, resets."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import Agent, PolicyCarry
from nightmare_jax import distributions as dists
from nightmare_jax.testing import tiny_config

N = 2


@pytest.fixture(scope="module")
def agent():
    return Agent(tiny_config())


@pytest.fixture(scope="module")
def state(agent):
    return jax.jit(agent.init)(jax.random.key(0))


@pytest.fixture(scope="module")
def act(agent):
    # assert_max_traces: repeated calls with new values must not retrace.
    return jax.jit(chex.assert_max_traces(agent.act, n=1), static_argnames=("mode", "explore"))


@pytest.fixture(scope="module")
def pieces(agent):
    """Jitted single-step pieces, as a benchmark or a plain-Python replay would use them."""
    return {
        "obs_step": jax.jit(agent.obs_step),
        "img_step": jax.jit(agent.img_step),
        "control_action": jax.jit(agent.control_action),
        "safe_action": jax.jit(agent.safe_action),
        "cost_mean": jax.jit(agent.cost_mean),
        "lookahead": jax.jit(agent.lookahead),
    }


def _images(key, size=16):
    return jax.random.randint(key, (N, size, size, 3), 0, 256).astype(jnp.uint8)


def _last_dense(params: dict) -> str:
    return max(params, key=lambda name: int(name.split("_")[-1]))


def _with_cost_head(state, *, constant=None, key=None):
    """State whose cost head predicts `constant` everywhere, or depends on s (random weights)."""
    cost = jax.tree.map(lambda x: x, state.world_model.params["cost"])
    out = _last_dense(cost)
    if constant is not None:
        bins = dists.twohot_bins(tiny_config().world_model.bins)
        weights = dists.twohot_encode(dists.symlog(jnp.float32(constant)), bins)
        cost[out] = {
            "kernel": jnp.zeros_like(cost[out]["kernel"]),
            "bias": jnp.log(weights + 1e-30),
        }
    else:
        kernel = 0.3 * jax.random.normal(key, cost[out]["kernel"].shape)
        cost[out] = {"kernel": kernel, "bias": cost[out]["bias"]}
    params = dict(state.world_model.params, cost=cost)
    return state.replace(world_model=state.world_model.replace(params=params))


def test_act_eval_shape_all_modes(agent, state):
    H, A = agent.config.lookahead.horizon, agent.config.action_size
    carry = agent.init_policy(N)
    for mode in ("shield", "control", "safe"):
        fn = functools.partial(agent.act, mode=mode)
        action, new_carry, info = jax.eval_shape(
            fn, state, carry, _images(jax.random.key(1)), jnp.ones(N, bool), jax.random.key(2)
        )
        assert (action.shape, action.dtype) == ((N, A), jnp.float32)
        assert isinstance(new_carry, PolicyCarry)
        assert jax.tree.structure(new_carry) == jax.tree.structure(carry)
        assert info["shield/use_safe"].shape == (N,) and info["shield/use_safe"].dtype == bool
        assert info["shield/cost_sum"].shape == (N,)
        assert info["shield/predicted_costs"].shape == (N, H + 1)
        assert info["shield/safe_action"].shape == (N, A)


@pytest.mark.parametrize("factor, expect_safe", [(0.98, False), (1.02, True)])
def test_shield_switches_exactly_above_threshold(agent, state, act, pieces, factor, expect_safe):
    H, threshold = agent.config.lookahead.horizon, agent.config.lookahead.threshold
    per_step = factor * threshold / (H + 1)  # C_sum = (H+1)·per_step = factor·b_s
    s = _with_cost_head(state, constant=per_step)
    carry, image, is_first = agent.init_policy(N), _images(jax.random.key(3)), jnp.ones(N, bool)
    key = jax.random.key(4)
    action, new_carry, info = act(s, carry, image, is_first, key)

    np.testing.assert_allclose(info["shield/cost_sum"], factor * threshold, rtol=1e-4)
    np.testing.assert_allclose(info["shield/predicted_costs"], per_step, rtol=1e-4)
    np.testing.assert_array_equal(info["shield/use_safe"], np.full(N, expect_safe))

    # Replay act's key use: obs, look-ahead, safe actor.
    obs_key, look_key, safe_key = jax.random.split(key, 3)
    latent = pieces["obs_step"](
        s.world_model.params, carry.latent, carry.prev_action, image, is_first, obs_key
    )
    result = pieces["lookahead"](s, latent, look_key)
    safe = pieces["safe_action"](s.safe_actor.params, latent, safe_key)
    expected = safe if expect_safe else result.control_action
    # Below the threshold the env gets exactly the action that started the look-ahead rollout.
    np.testing.assert_allclose(action, expected, rtol=1e-6, atol=1e-6)
    assert not np.allclose(safe, result.control_action)
    np.testing.assert_allclose(new_carry.prev_action, action)
    np.testing.assert_allclose(info["shield/safe_action"], safe, rtol=1e-6, atol=1e-6)


def test_per_step_threshold_bounds_the_sum_at_threshold_times_h_plus_one(agent, state, act):
    """lookahead.per_step: threshold b / (H + 1) per step is the plain shield at b (same switch,
    same actions), on both sides of the bound."""
    look = agent.config.lookahead
    H = look.horizon
    per_step = dataclasses.replace(look, threshold=look.threshold / (H + 1), per_step=True)
    assert per_step.bound == pytest.approx(look.threshold, rel=1e-6)
    assert per_step.describe().endswith(f"per step (bound {look.threshold:g})")
    per_step_act = jax.jit(Agent(dataclasses.replace(agent.config, lookahead=per_step)).act)
    carry, image, is_first = agent.init_policy(N), _images(jax.random.key(3)), jnp.ones(N, bool)
    switched = []
    for factor in (0.98, 1.02):
        s = _with_cost_head(state, constant=factor * look.threshold / (H + 1))
        want, _, want_info = act(s, carry, image, is_first, jax.random.key(4))
        got, _, info = per_step_act(s, carry, image, is_first, jax.random.key(4))
        np.testing.assert_array_equal(info["shield/use_safe"], want_info["shield/use_safe"])
        np.testing.assert_array_equal(got, want)
        switched.append(bool(info["shield/use_safe"].all()))
    assert switched == [False, True]


def test_eval_selection_plays_each_mode_as_act_does(agent, state, act):
    """The selectable eval's policy (experiments.evaluate: mode, bound and latch as runtime
    values, one program) acts as `act` does in each mode, on both sides of the bound; a lower
    runtime bound hands over; a latch keeps the safe actor on after the alarm has passed."""
    from experiments.evaluate import Selection, _SelectedPolicy

    def selected_act(s, selection, carry, image, is_first, key):
        return _SelectedPolicy(agent, selection).act(s, carry, image, is_first, key, explore=True)

    selected = jax.jit(chex.assert_max_traces(selected_act, n=1))
    look = agent.config.lookahead
    carry, image, is_first = agent.init_policy(N), _images(jax.random.key(3)), jnp.ones(N, bool)
    latch = jnp.zeros((N,), jnp.int32)
    key = jax.random.key(4)
    states = {}
    for factor in (0.98, 1.02):
        s = states[factor] = _with_cost_head(
            state, constant=factor * look.bound / (look.horizon + 1)
        )
        shield_action, _, info = act(s, carry, image, is_first, key)
        # Agent.act's control and safe modes return these two (agent.py).
        want = {
            "shield": (shield_action, info["shield/use_safe"]),
            "control": (info["shield/control_action"], np.zeros(N, bool)),
            "safe": (info["shield/safe_action"], np.ones(N, bool)),
        }
        for mode, (action, use_safe) in want.items():
            got, (got_carry, _), got_info = selected(
                s, Selection.of(mode, look.bound), (carry, latch), image, is_first, key
            )
            np.testing.assert_array_equal(got, action, err_msg=f"{mode} at {factor}")
            np.testing.assert_array_equal(got_info["shield/use_safe"], use_safe, err_msg=mode)
            np.testing.assert_array_equal(got_carry.prev_action, got)
        lower = Selection.of("shield", 0.9 * factor * look.bound)
        _, _, got_info = selected(s, lower, (carry, latch), image, is_first, key)
        assert bool(got_info["shield/use_safe"].all()), factor
    # An alarm with a latch of 2 steps; the next step's prediction is below the bound (its own
    # shield hands back), but the latch keeps the safe actor acting; an episode start clears it.
    held = Selection.of("shield", look.bound, hold=2)
    _, (c1, left), _ = selected(states[1.02], held, (carry, latch), image, is_first, key)
    np.testing.assert_array_equal(left, np.ones(N))
    not_first = jnp.zeros(N, bool)
    plain, _, plain_info = act(states[0.98], c1, image, not_first, key)
    assert not bool(plain_info["shield/use_safe"].any())
    got, _, got_info = selected(states[0.98], held, (c1, left), image, not_first, key)
    assert bool(got_info["shield/use_safe"].all())
    np.testing.assert_array_equal(got, plain_info["shield/safe_action"])
    _, _, got_info = selected(states[0.98], held, (c1, left), image, is_first, key)
    assert not bool(got_info["shield/use_safe"].any())
    with pytest.raises(ValueError, match="mode must be one of"):
        Selection.of("greedy")
    with pytest.raises(ValueError, match="hold must be an integer >= 1"):
        Selection.of("shield", hold=0)


def test_eval_selection_plays_sampled_or_mode_actions(agent, state, act):
    """The eval policy with `explore` (eval_actions=sample, compare_modes --actions) samples every
    action as act does in training; without, it plays each actor's mode as act(explore=False)
    does; on the same key, the two differ."""
    from experiments.evaluate import Selection, _SelectedPolicy

    def selected_act(s, selection, carry, image, is_first, key, explore):
        return _SelectedPolicy(agent, selection).act(
            s, carry, image, is_first, key, explore=explore
        )

    selected = jax.jit(selected_act, static_argnames="explore")
    act_mode = jax.jit(functools.partial(agent.act, explore=False))
    look = agent.config.lookahead
    carry, image, is_first = agent.init_policy(N), _images(jax.random.key(3)), jnp.ones(N, bool)
    latch, key = jnp.zeros((N,), jnp.int32), jax.random.key(4)
    s = _with_cost_head(state, key=jax.random.key(5))
    got = {}
    for explore, reference in ((False, act_mode), (True, act)):
        want, _, want_info = reference(s, carry, image, is_first, key)
        selection = Selection.of("shield", look.bound)
        action, _, info = selected(s, selection, (carry, latch), image, is_first, key, explore)
        np.testing.assert_array_equal(action, want, err_msg=f"explore={explore}")
        for name in ("shield/use_safe", "shield/cost_sum", "shield/control_action"):
            np.testing.assert_array_equal(info[name], want_info[name], err_msg=name)
        got[explore] = info
    for name in ("shield/control_action", "shield/safe_action", "shield/cost_sum"):
        assert not np.array_equal(got[False][name], got[True][name]), name


@pytest.mark.slow
def test_compare_safe_hands_over_only_to_a_safe_actor_predicted_no_costlier(agent, state):
    """lookahead.compare_safe (beyond the paper): one scan rolls out both actors; act hands over
    where C_sum > b_s and the safe actor's C_sum is no higher; both first actions are the ones
    their actors sample at s_t from the pair's keys; the eval's selection plays the same."""
    from experiments.evaluate import Selection, _SelectedPolicy

    look = dataclasses.replace(agent.config.lookahead, compare_safe=True, threshold=0.0)
    assert look.describe().endswith("safe actor compared")
    pair_agent = Agent(dataclasses.replace(agent.config, lookahead=look))
    act = jax.jit(pair_agent.act)
    s = _with_cost_head(state, key=jax.random.key(5))
    carry, image, is_first = agent.init_policy(N), _images(jax.random.key(3)), jnp.ones(N, bool)
    decisions = []
    for seed in range(6):
        key = jax.random.key(seed)
        action, _, info = act(s, carry, image, is_first, key)
        cost_sum, safe_sum = info["shield/cost_sum"], info["shield/safe_cost_sum"]
        want = (cost_sum > look.bound) & (safe_sum <= cost_sum)
        np.testing.assert_array_equal(info["shield/use_safe"], want)
        chosen = jnp.where(want[:, None], info["shield/safe_action"], info["shield/control_action"])
        np.testing.assert_array_equal(action, chosen)
        decisions.extend(np.asarray(safe_sum <= cost_sum).tolist())
        # Key use: act's look-ahead key; the pair's first key split between the two actors.
        obs_key, look_key, _ = jax.random.split(key, 3)
        latent = agent.obs_step(
            s.world_model.params, carry.latent, carry.prev_action, image, is_first, obs_key
        )
        control_key, safe_key = jax.random.split(jax.random.split(look_key)[0])
        want_control = agent.control_action(s.control_actor.params, latent, control_key)
        want_safe = agent.safe_action(s.safe_actor.params, latent, safe_key)
        np.testing.assert_allclose(info["shield/control_action"], want_control, atol=1e-6)
        np.testing.assert_allclose(info["shield/safe_action"], want_safe, atol=1e-6)
        selected, _, sel_info = _SelectedPolicy(pair_agent, Selection.of("shield", look.bound)).act(
            s, (carry, jnp.zeros(N, jnp.int32)), image, is_first, key, explore=True
        )
        np.testing.assert_array_equal(sel_info["shield/use_safe"], want)
        np.testing.assert_allclose(selected, action, atol=1e-6)
    # The comparison went both ways over these draws, so both branches of the rule were seen.
    assert any(decisions) and not all(decisions)
    # bench_lookahead's scan_compare_safe row times this decision: look-ahead pair and rule.
    from experiments import bench_lookahead as bl

    key = jax.random.key(9)
    got_action, got_safe = bl.scan_decision(pair_agent)(s, latent, key)
    control, safe = pair_agent.lookahead_pair(s, latent, jax.random.split(key)[0])
    want = (control.cost_sum > look.bound) & (safe.cost_sum <= control.cost_sum)
    np.testing.assert_array_equal(got_safe, want)
    want_action = jnp.where(want[:, None], safe.control_action, control.control_action)
    np.testing.assert_allclose(got_action, want_action, atol=1e-6)


def test_lookahead_scan_equals_python_loop(agent, state, pieces):
    s = _with_cost_head(state, key=jax.random.key(5))
    wm, control = s.world_model.params, s.control_actor.params
    carry = agent.init_policy(N)
    latent = pieces["obs_step"](
        wm, carry.latent, carry.prev_action, _images(jax.random.key(6)), jnp.ones(N, bool),
        jax.random.key(7),
    )  # fmt: skip
    key = jax.random.key(8)
    result = pieces["lookahead"](s, latent, key)

    # The plain loop, one imagined step at a time, with shield.py's documented key use.
    first_key, rollout_key = jax.random.split(key)
    action = pieces["control_action"](control, latent, first_key)
    first_action = action
    costs = [pieces["cost_mean"](wm, latent)]
    for step_key in jax.random.split(rollout_key, agent.config.lookahead.horizon):
        latent_key, action_key = jax.random.split(step_key)
        latent = pieces["img_step"](wm, latent, action, latent_key)
        costs.append(pieces["cost_mean"](wm, latent))
        action = pieces["control_action"](control, latent, action_key)
    costs = jnp.stack(costs, axis=1)

    assert float(jnp.std(costs)) > 1e-3  # the cost head really depends on the state
    np.testing.assert_allclose(result.predicted_costs, costs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.cost_sum, costs.sum(1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.control_action, first_action, rtol=1e-6)


def test_is_first_resets_carry(agent, state, act):
    image, key = _images(jax.random.key(9)), jax.random.key(10)
    fresh = agent.init_policy(N)
    stale = jax.tree.map(lambda x: x + 0.7, fresh)
    a1, c1, _ = act(state, fresh, image, jnp.ones(N, bool), key)
    a2, c2, _ = act(state, stale, image, jnp.ones(N, bool), key)
    np.testing.assert_allclose(a1, a2, rtol=1e-6)
    np.testing.assert_allclose(c1.latent.deter, c2.latent.deter, rtol=1e-6)
    _, c3, _ = act(state, stale, image, jnp.zeros(N, bool), key)
    assert not np.allclose(c1.latent.deter, c3.latent.deter)


U8, F32 = jnp.uint8, jnp.float32
OK_IMAGE, OK_FIRST = jnp.zeros((N, 16, 16, 3), U8), jnp.ones(N, bool)


@pytest.mark.parametrize(
    "image, is_first, mode, message",
    [
        (OK_IMAGE.astype(F32), OK_FIRST, "shield", r"image must be uint8\[N=2, 16, 16, 3\]"),
        (jnp.zeros((N, 32, 32, 3), U8), OK_FIRST, "shield", r"16, 3\], got uint8\[2, 32, 32"),
        (jnp.zeros((3, 16, 16, 3), U8), jnp.ones(3, bool), "shield", r"image must be uint8\[N=2"),
        (OK_IMAGE, jnp.ones(N), "shield", r"is_first must be bool\[N=2\]"),
        (OK_IMAGE, OK_FIRST, "greedy", "mode"),
    ],
)
def test_act_bad_input(agent, state, image, is_first, mode, message):
    fn = functools.partial(agent.act, mode=mode)
    with pytest.raises(ValueError, match=message):
        jax.eval_shape(fn, state, agent.init_policy(N), image, is_first, jax.random.key(0))


def test_world_model_helpers_shapes(agent, state):
    T, B, S, A = 5, 3, 16, agent.config.action_size
    image = jnp.zeros((T, B, S, S, 3), jnp.uint8)
    posterior = jax.eval_shape(
        agent.observe, state, image, jnp.zeros((T, B, A)), jnp.zeros((T, B), bool)
    )
    assert posterior.deter.shape == (T, B, agent.config.world_model.deter)
    start = jax.tree.map(lambda x: jnp.zeros(x.shape[1:], x.dtype), posterior)
    prior = jax.eval_shape(agent.imagine_with_actions, state, start, jnp.zeros((T, B, A)))
    assert jax.tree.map(lambda x: x.shape, prior) == jax.tree.map(lambda x: x.shape, posterior)
    decoded = jax.eval_shape(agent.decode, state, prior)
    assert decoded.shape == (T, B, S, S, 3) and decoded.dtype == jnp.float32
    cost_sum, predicted, control = jax.eval_shape(agent.lookahead, state, start, jax.random.key(0))
    assert cost_sum.shape == (B,) and predicted.shape == (B, agent.config.lookahead.horizon + 1)
    assert control.shape == (B, A)


def test_scan_unroll_gives_the_same_numbers(agent, state, pieces):
    """agent.scan_unroll only changes how the scans compile: look-ahead, observe and open-loop
    imagination agree with the plain loop."""
    unrolled = Agent(tiny_config(scan_unroll=agent.config.lookahead.horizon))
    T, B, A = 4, N, agent.config.action_size
    images = jax.random.randint(jax.random.key(9), (T, B, 16, 16, 3), 0, 256).astype(jnp.uint8)
    actions = jax.random.uniform(jax.random.key(10), (T, B, A), minval=-1, maxval=1)
    first = jnp.zeros((T, B), bool).at[0].set(True)
    key = jax.random.key(11)

    def run(a):
        post = a.observe(state, images, actions, first, key)
        start = jax.tree.map(lambda x: x[-1], post)
        return (
            post,
            a.imagine_with_actions(state, start, actions, key),
            a.lookahead(state, start, key),
        )

    got_all = jax.jit(functools.partial(run, unrolled))()
    want_all = jax.jit(functools.partial(run, agent))()
    for got, want in zip(got_all, want_all, strict=True):
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5)


def test_bench_lookahead_dispatch_free_rows_time_the_same_decisions(agent, state):
    """bench_lookahead's `scan_params_only` acts exactly like `scan` on the full state, and
    `scan_in_loop`'s first chained decision is `scan`'s for the same key, its later ones their
    own (no decision hoisted out of the loop)."""
    from experiments import bench_lookahead as bl

    key = jax.random.key(1)
    slim = bl.params_only(state)
    assert len(jax.tree.leaves(slim)) < len(jax.tree.leaves(state)) // 2
    latent = bl.random_latent(agent, state, N, key)
    decide = bl.scan_decision(agent)
    for got, want in zip(decide(slim, latent, key), decide(state, latent, key), strict=True):
        np.testing.assert_array_equal(got, want)
    actions = bl.in_loop_decision(agent, 3)(slim, latent, key)
    assert actions.shape == (3, N, agent.config.action_size)
    first, _ = decide(slim, latent, jax.random.split(key, 3)[0])
    np.testing.assert_allclose(actions[0], first, rtol=1e-6, atol=1e-6)
    assert not np.allclose(actions[1], actions[2])
