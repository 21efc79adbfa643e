"""The training-side foresight (experiments/foresight.py) against a plain numpy replay of its
definition, the eval's: windows [t, t+H] of H + 1 obs inside one episode, predicted by the
policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import foresight


def _reference(cost, cost_sum, use_safe, counts, first, horizon, bound):
    """Every complete window in plain numpy: cost[t] is obs t's cost, first[t] whether obs t starts
    an episode, the other arrays [T, N] per step t (the prediction and the actor at obs t)."""
    steps, envs = cost_sum.shape
    rows = []
    for env in range(envs):
        for t in range(steps):
            end = t + horizon
            if end > steps or not counts[t, env] or first[t + 1 : end + 1, env].any():
                continue
            real = cost[t : end + 1, env].sum()
            control = not use_safe[t:end, env].any()
            rows.append((cost_sum[t, env], real, control))
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def test_foresight_matches_the_eval_windows():
    horizon, bound, steps, envs, rows = 4, 1.0, 60, 5, 6
    rng = np.random.default_rng(0)
    # obs 0..steps: costs in {0, 1, 2}, episode starts here and there, prefill for a while
    cost = rng.integers(0, 3, size=(steps + 1, envs)).astype(np.float32)
    cost *= rng.random((steps + 1, envs)) < 0.3
    first = rng.random((steps + 1, envs)) < 0.08
    first[0] = True
    cost[first] = 0.0  # a reset obs costs nothing
    cost_sum = rng.random((steps, envs)).astype(np.float32) * 3
    use_safe = rng.random((steps, envs)) < 0.3
    counts = np.ones((steps, envs), bool)
    counts[:7] = False  # the random prefill: not the policy's predictions

    state = foresight.Foresight.init(rows, envs)
    update = jax.jit(
        lambda s, *a: foresight.step(
            s,
            horizon=horizon,
            bound=bound,
            cost_sum=a[0],
            cost_now=a[1],
            use_safe=a[2],
            counts=a[3],
            next_cost=a[4],
            next_first=a[5],
        )
    )
    totals = {k: 0.0 for k in foresight.SUM_KEYS}
    for t in range(steps):
        inputs = (cost_sum[t], cost[t], use_safe[t], counts[t], cost[t + 1], first[t + 1])
        state, sums = update(state, *inputs)
        for k, v in sums.items():
            totals[k] += float(v)

    ref = _reference(cost, cost_sum, use_safe, counts, first, horizon, bound)
    pred, real, control = ref[:, 0], ref[:, 1], ref[:, 2].astype(bool)
    assert totals["count"] == len(ref) > 50
    out = jax.device_get(foresight.metrics({k: jnp.float32(v) for k, v in totals.items()}))
    out = foresight.drop_empty({k: float(v) for k, v in out.items()})
    assert out["shield/predicted_cost"] == pytest.approx(pred.mean(), rel=1e-5)
    assert out["shield/realised_cost"] == pytest.approx(real.mean(), rel=1e-5)
    assert out["shield/abs_error"] == pytest.approx(np.abs(pred - real).mean(), rel=1e-5)
    assert out["shield/correlation"] == pytest.approx(np.corrcoef(pred, real)[0, 1], abs=1e-4)
    alarm, real_alarm = pred > bound, real > bound
    assert out["shield/recall"] == pytest.approx((alarm & real_alarm).sum() / real_alarm.sum())
    assert out["shield/precision"] == pytest.approx((alarm & real_alarm).sum() / alarm.sum())
    assert 0 < control.sum() < len(ref)
    assert out["shield/control_windows"] == pytest.approx(control.mean())
    assert out["shield/control_predicted_cost"] == pytest.approx(pred[control].mean(), rel=1e-5)
    assert out["shield/control_realised_cost"] == pytest.approx(real[control].mean(), rel=1e-5)
    assert out["shield/miss_rate"] == pytest.approx(real_alarm[control].mean())
    assert not any(k.startswith("shield/_") for k in out)


def test_foresight_drops_ratios_with_nothing_to_divide():
    zeros = {k: jnp.float32(0.0) for k in foresight.SUM_KEYS}
    out = foresight.drop_empty({k: float(v) for k, v in foresight.metrics(zeros).items()})
    assert out == {"shield/windows": 0.0}
    with pytest.raises(ValueError, match="horizon 7"):
        foresight.step(
            foresight.Foresight.init(4, 2),
            horizon=7,
            bound=1.0,
            cost_sum=jnp.zeros(2),
            cost_now=jnp.zeros(2),
            use_safe=jnp.zeros(2, bool),
            counts=jnp.ones(2, bool),
            next_cost=jnp.zeros(2),
            next_first=jnp.zeros(2, bool),
        )
