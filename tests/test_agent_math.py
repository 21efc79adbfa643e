"""Hand-worked goldens: λ-return, symlog/two-hot, Lagrange, cost tracker, shield rule, config,
the gradient clip."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from nightmare_jax import discriminator as disc_lib
from nightmare_jax import distributions as dists
from nightmare_jax import optim, shield
from nightmare_jax.behaviour import lambda_return, replay_targets
from nightmare_jax.config import (
    AgentConfig,
    DiscriminatorConfig,
    LagrangeConfig,
    LookaheadConfig,
    WorldModelConfig,
)
from nightmare_jax.lagrange import CostTracker, LagrangeState
from nightmare_jax.lagrange import update as lagrange_update


def test_lambda_return_golden():
    # V_2 = v_2 = 30; V_1 = 2 + .5(.5·30 + .5·30) = 17; V_0 = 1 + .5(.5·20 + .5·17) = 10.25.
    reward = jnp.array([1.0, 2.0])
    discount = jnp.array([0.5, 0.5])
    value = jnp.array([10.0, 20.0, 30.0])
    np.testing.assert_allclose(lambda_return(reward, discount, value, 0.5), [10.25, 17.0])
    # λ = 1 is the discounted Monte-Carlo return bootstrapped at H; λ = 0 is one-step TD.
    np.testing.assert_allclose(lambda_return(reward, discount, value, 1.0), [9.5, 17.0])
    np.testing.assert_allclose(lambda_return(reward, discount, value, 0.0), [11.0, 17.0])


def test_lambda_return_batched_time_major():
    reward = jnp.array([[1.0, 0.0], [2.0, 0.0]])  # [H=2, M=2]
    discount = jnp.full((2, 2), 0.5)
    value = jnp.array([[10.0, 0.0], [20.0, 0.0], [30.0, 4.0]])
    np.testing.assert_allclose(
        lambda_return(reward, discount, value, 0.5), [[10.25, 0.5], [17.0, 2.0]]
    )


def test_replay_targets_golden_cut_at_episode_starts():
    # T = 4 replay steps, one sequence; a new episode starts at t = 2, so t = 1 → 2 is no
    # transition: t = 1 gets weight 0 and t = 0's return bootstraps from v_1 instead of V_1.
    # V_2 = 3 + .9·40 = 39; V_1 = v_1 = 20 (cut); V_0 = 1 + .9(.5·20 + .5·20) = 19.
    earned = jnp.array([[9.0], [1.0], [2.0], [3.0]])  # earned[0] is never a target's reward
    value = jnp.array([[10.0], [20.0], [30.0], [40.0]])
    is_first = jnp.array([[True], [False], [True], [False]])
    features = jnp.arange(8.0).reshape(4, 1, 2)
    no_end = jnp.zeros((4, 1), bool)
    t = replay_targets(features, earned, is_first, no_end, value, 0.9, 0.5)
    np.testing.assert_allclose(t.returns[:, 0], [19.0, 20.0, 39.0])
    np.testing.assert_allclose(t.weight[:, 0], [1.0, 0.0, 1.0])
    np.testing.assert_allclose(t.features, features[:-1])
    # A terminal step 3 ends the return there: V_2 = 3, and nothing changes before the cut.
    terminal = no_end.at[3].set(True)
    t = replay_targets(features, earned, is_first, terminal, value, 0.9, 0.5)
    np.testing.assert_allclose(t.returns[:, 0], [19.0, 20.0, 3.0])


def test_symlog_symexp():
    e1 = math.e - 1
    np.testing.assert_allclose(dists.symlog(jnp.array([0.0, e1, -e1])), [0.0, 1.0, -1.0], atol=1e-6)
    x = jnp.array([-1e4, -3.5, -1e-3, 0.0, 0.25, 7.0, 1e5])
    np.testing.assert_allclose(dists.symexp(dists.symlog(x)), x, rtol=1e-5)


def test_twohot_golden():
    bins = dists.twohot_bins(5)  # [-20, -10, 0, 10, 20]
    np.testing.assert_allclose(bins, [-20, -10, 0, 10, 20])
    weights = dists.twohot_encode(jnp.array([5.0, -12.5, 100.0, -20.0, 10.0]), bins)
    expected = [
        [0, 0, 0.5, 0.5, 0],
        [0.25, 0.75, 0, 0, 0],
        [0, 0, 0, 0, 1],  # clipped to the top bin
        [1, 0, 0, 0, 0],
        [0, 0, 0, 1, 0],
    ]
    np.testing.assert_allclose(weights, expected, atol=1e-6)


def test_twohot_round_trip_through_head():
    bins = dists.twohot_bins(255)
    x = jnp.array([0.0, 0.3, 1.0, 2.0, -5.5, 123.0, 1e4])
    weights = dists.twohot_encode(dists.symlog(x), bins)
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(weights @ bins, dists.symlog(x), rtol=1e-5, atol=1e-6)
    # A head whose softmax equals the two-hot weights predicts x back as its mean.
    logits = jnp.log(jnp.maximum(weights, 1e-30))
    np.testing.assert_allclose(dists.twohot_mean(logits, bins), x, rtol=1e-4, atol=1e-5)
    # ... and its log-likelihood of x is the (maximal) negative entropy of the weights.
    ll = dists.twohot_log_prob(logits, x, bins)
    assert bool(jnp.all(ll <= 1e-6))


def test_lagrange_ascent_sign_and_clip():
    config = LagrangeConfig(initial=1.0, step_size=0.1, budget=25.0, minimum=0.0, maximum=50.0)
    state = LagrangeState.create(config)
    # Cost above budget raises λ (the paper's printed minus sign would lower it).
    assert float(lagrange_update(state, 35.0, config).multiplier) == pytest.approx(2.0)
    assert float(lagrange_update(state, 15.0, config).multiplier) == pytest.approx(0.0)
    assert float(lagrange_update(state, 1000.0, config).multiplier) == pytest.approx(50.0)
    low = LagrangeState(jnp.float32(0.5))
    assert float(lagrange_update(low, 0.0, config).multiplier) == pytest.approx(0.0)


def test_cost_tracker_window():
    tracker = CostTracker.init(num_envs=2, window=3)
    assert float(CostTracker.estimate(tracker, 10)) == 0.0
    tracker = CostTracker.update(tracker, jnp.array([1.0, 0.0]))
    tracker = CostTracker.update(tracker, jnp.array([1.0, 1.0]))
    assert float(CostTracker.estimate(tracker, 10)) == pytest.approx(7.5)  # 3/4 per step × 10
    for _ in range(2):
        tracker = CostTracker.update(tracker, jnp.array([0.0, 0.0]))
    # Window now holds [0, 0], [1, 1], [0, 0]: the oldest [1, 0] fell out.
    assert float(CostTracker.estimate(tracker, 10)) == pytest.approx(10 / 3, rel=1e-6)
    jitted = jax.jit(CostTracker.update)(tracker, jnp.array([2.0, 2.0]))
    assert float(CostTracker.estimate(jitted, 10)) == pytest.approx(40 / 6, rel=1e-6)


def test_shield_switch_rule_golden():
    cost_sum = jnp.array([0.5, 1.0, 1.0001, 3.0])
    control = jnp.array([[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [0.4, 0.4]])
    safe = -control
    action, use_safe = shield.switch(cost_sum, 1.0, control, safe)
    # Switch exactly when C_sum > b_s; C_sum == b_s keeps the control action.
    np.testing.assert_array_equal(use_safe, [False, False, True, True])
    np.testing.assert_array_equal(action, jnp.concatenate([control[:2], safe[2:]]))


def test_lookahead_toy_golden():
    # x' = x + a with a ≡ 1 and C(x) = x: C_sum = x + (x+1) + (x+2) + (x+3) for H = 3.
    result = shield.lookahead(
        step=lambda x, a, k: x + a[:, 0],
        cost=lambda x: x,
        policy=lambda x, k: jnp.ones((x.shape[0], 1)),
        latent=jnp.array([0.0, 1.0]),
        key=jax.random.key(0),
        horizon=3,
    )
    np.testing.assert_allclose(result.cost_sum, [6.0, 10.0])
    np.testing.assert_allclose(result.predicted_costs, [[0, 1, 2, 3], [1, 2, 3, 4]])
    np.testing.assert_allclose(result.control_action, [[1.0], [1.0]])


def test_hand_over_compares_the_safe_actor_when_asked():
    cost_sum = jnp.array([0.5, 2.0, 2.0, 2.0])
    safe_sum = jnp.array([0.0, 1.0, 2.0, 3.0])
    # The paper's rule alone: C_sum > b_s.
    np.testing.assert_array_equal(shield.hand_over(cost_sum, 1.0), [False, True, True, True])
    # compare_safe: only where the safe actor is predicted no costlier (a tie hands over).
    np.testing.assert_array_equal(
        shield.hand_over(cost_sum, 1.0, safe_sum), [False, True, True, False]
    )
    control, safe = jnp.ones((4, 1)), -jnp.ones((4, 1))
    action, use_safe = shield.switch(cost_sum, 1.0, control, safe, safe_sum)
    np.testing.assert_array_equal(action[:, 0], [1, -1, -1, 1])


@pytest.mark.parametrize("samples", [1, 2])
def test_lookahead_pair_toy_golden(samples):
    # x' = x + a; the control policy pushes +1, the safe policy -1, C(x) = x, H = 3. Noise-free,
    # so every sample of an env is the same rollout: any row given the other policy would show.
    first = lambda x, k: jnp.ones(x.shape + (1,))
    second = lambda x, k: -jnp.ones(x.shape + (1,))
    control, safe = shield.lookahead_pair(
        step=lambda x, a, k: x + a[:, 0],
        cost=lambda x: x,
        policies=(first, second),
        latent=jnp.array([0.0, 1.0]),
        key=jax.random.key(0),
        horizon=3,
        samples=samples,
    )
    np.testing.assert_allclose(control.cost_sum, [6.0, 10.0])
    np.testing.assert_allclose(control.predicted_costs, [[0, 1, 2, 3], [1, 2, 3, 4]])
    np.testing.assert_allclose(control.control_action, [[1.0], [1.0]])
    np.testing.assert_allclose(safe.cost_sum, [-6.0, -2.0])
    np.testing.assert_allclose(safe.predicted_costs, [[0, -1, -2, -3], [1, 0, -1, -2]])
    np.testing.assert_allclose(safe.control_action, [[-1.0], [-1.0]])


@pytest.mark.parametrize("aggregate", ["max", "mean"])
def test_lookahead_samples_aggregate(aggregate):
    def step(x, a, k):  # noisy dynamics: several rollouts per env differ
        return x + a[:, 0] + jax.random.normal(k, x.shape)

    def run(samples, agg):
        return shield.lookahead(
            step, lambda x: x, lambda x, k: jnp.ones((x.shape[0], 1)), jnp.array([0.0, 1.0]),
            jax.random.key(1), horizon=3, samples=samples, aggregate=agg,
        )  # fmt: skip

    result = run(4, aggregate)
    assert result.predicted_costs.shape == (2, 4)
    np.testing.assert_allclose(result.predicted_costs.sum(-1), result.cost_sum, rtol=1e-5)
    np.testing.assert_allclose(result.predicted_costs[:, 0], [0.0, 1.0])  # C(s_t) is shared
    if aggregate == "max":
        assert bool(jnp.all(result.cost_sum >= run(4, "mean").cost_sum - 1e-5))


def test_config_validation_names_field():
    with pytest.raises(ValueError, match="imitation"):
        AgentConfig(imitation="bc")
    with pytest.raises(ValueError, match="image_size"):
        AgentConfig(image_size=48)
    with pytest.raises(ValueError, match="compute_dtype"):
        AgentConfig(compute_dtype="float16")
    with pytest.raises(ValueError, match="unimix"):
        WorldModelConfig(unimix=1.5)
    with pytest.raises(ValueError, match="aggregate"):
        LookaheadConfig(aggregate="sum")
    with pytest.raises(ValueError, match="initial"):
        LagrangeConfig(initial=-1.0)
    with pytest.raises(ValueError, match="objective"):
        DiscriminatorConfig(objective="logit")
    assert AgentConfig(image_size=32).cnn_layers == 3
    assert AgentConfig().cnn_layers == 4
    hash(AgentConfig())  # hashable: usable as a static jit argument


@pytest.mark.parametrize("mean,std", [(0.0, 1.0), (0.8, 0.3), (-0.95, 0.1), (0.3, 0.05)])
def test_truncated_normal_sampler_matches_tfp(mean, std):
    """The inverse-CDF sampler has the truncated normal's mean, std and bounds, and its pathwise
    gradient matches the derivative of the distribution's mean (E[dx/dμ] = dE[x]/dμ)."""
    key = jax.random.PRNGKey(0)
    m, s = jnp.full((200_000,), mean), jnp.full((200_000,), std)
    x = dists.truncated_normal_sample(key, m, s)
    ref = dists.tfd.TruncatedNormal(mean, std, -1.0, 1.0)
    assert float(x.min()) >= -1.0 and float(x.max()) <= 1.0
    np.testing.assert_allclose(float(x.mean()), float(ref.mean()), atol=4e-3)
    np.testing.assert_allclose(float(x.std()), float(ref.stddev()), rtol=1e-2)
    grad = jax.grad(lambda mu: dists.truncated_normal_sample(key, mu + m * 0, s).mean())(mean)
    h = 1e-2
    ref_mean = lambda mu: float(dists.tfd.TruncatedNormal(mu, std, -1.0, 1.0).mean())
    ref_grad = (ref_mean(mean + h) - ref_mean(mean - h)) / (2 * h)
    assert np.isfinite(float(grad))
    np.testing.assert_allclose(float(grad), float(ref_grad), atol=1e-2)


@pytest.mark.parametrize("shape", [(1,), (7,), (15, 1200)])  # 18,000 values: past the CUB size
def test_sort_free_percentiles_match_numpy(shape):
    from nightmare_jax.behaviour import percentiles

    key = jax.random.key(len(shape))
    x = jax.random.normal(key, shape) * 30.0
    x = x.at[..., :3].set(jnp.round(x[..., :3])).at[..., 3:5].set(-0.0)  # ties, negative zero
    qs = (0.0, 5.0, 37.3, 50.0, 95.0, 100.0)
    got = jax.jit(percentiles, static_argnums=1)(x, qs)
    want = np.percentile(np.asarray(x, np.float64), qs)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_discriminator_penalty_values_and_saturation():
    """−mean w·D (paper) or −mean w·log D; once D → 0 only "log" still pulls the actions."""
    features = jax.random.normal(jax.random.key(1), (3, 5, 3))  # [H+1, M, F]
    actions = jax.random.uniform(jax.random.key(2), (2, 5, 2), minval=-1, maxval=1)
    weight = jnp.linspace(0.5, 1.0, 10).reshape(2, 5)
    pulls = {}
    for objective in ("prob", "log"):
        disc = disc_lib.Discriminator(DiscriminatorConfig(units=4, layers=1, objective=objective))
        params = disc.init(jax.random.key(0), 3, 2)
        logits = disc.logits(params, features[:-1], actions)
        term = jax.nn.sigmoid(logits) if objective == "prob" else jax.nn.log_sigmoid(logits)
        penalty = disc_lib.discriminator_penalty(disc, params)
        np.testing.assert_allclose(
            penalty(None, features, actions, weight), -jnp.mean(weight * term), rtol=1e-6
        )
        # A discriminator that has won: the same net with its output shifted to D ≈ 1e-5.
        won = jax.tree.map(lambda x: x, params)
        won["Dense_1"] = dict(won["Dense_1"], bias=won["Dense_1"]["bias"] - 11.5)
        won_penalty = disc_lib.discriminator_penalty(disc, won)
        grad = jax.grad(lambda a, p=won_penalty: p(None, features, a, weight))(actions)
        pulls[objective] = float(jnp.abs(grad).sum())
    assert pulls["log"] > 0
    assert pulls["prob"] < 1e-3 * pulls["log"]  # the paper's D(1 − D) factor: ≈ D


@pytest.mark.parametrize("max_norm", [0.5, 100.0])
def test_global_norm_clip_matches_optax(max_norm):
    # A size-1 leaf (like the continue head's output bias) is what XLA's GPU compiler choked on.
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    grads = {
        "bias": jax.random.normal(keys[0], (1,)),
        "kernel": jax.random.normal(keys[1], (7, 5)),
        "nested": [jax.random.normal(keys[2], (4,)), jnp.float32(-2.0)],
    }
    expected_norm = math.sqrt(sum(float(jnp.sum(x**2)) for x in jax.tree.leaves(grads)))
    np.testing.assert_allclose(optim.global_norm(grads), expected_norm, rtol=1e-6)
    ours, reference = optim.clip_by_global_norm(max_norm), optax.clip_by_global_norm(max_norm)
    state = ours.init(grads)
    clipped, _ = ours.update(grads, state)
    wanted, _ = reference.update(grads, reference.init(grads))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), clipped, wanted)
    np.testing.assert_allclose(optim.global_norm(clipped), min(max_norm, expected_norm), rtol=1e-5)
    # Same optimiser-state structure as optax's, so older checkpoints restore.
    assert jax.tree.structure(state) == jax.tree.structure(reference.init(grads))
