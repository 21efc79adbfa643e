"""The shield's foresight in training: how well each look-ahead's C_sum predicted the cost the
training envs then incurred (spec §5: "once the future is known").

The eval scores this on whole recorded episodes (`evaluate.summarise`); training never holds an
episode, so each env keeps a shift register of its last `rows` predictions instead: row k holds
the C_sum made k lockstep steps ago, the costs incurred since (from the cost of the obs it was
made on), whether the control actor took every action since, and whether the window still counts.
A window is [t, t+H] (H + 1 obs, as C_sum has H + 1 terms); it counts if the agent's policy made
the prediction (not the random prefill) and no episode boundary falls inside it. After H more
steps the row is complete and its numbers go into the epoch's sums; the metrics are
`evaluate.summarise`'s `eval/shield/*` under `shield/*`, from the training episodes' sampled
actions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from nightmare_jax import shield as shield_lib

# Per-step sums that `metrics` turns into the epoch's figures (each over completed windows).
SUM_KEYS = (
    "count",
    "pred",
    "real",
    "abs_error",
    "pred_sq",
    "real_sq",
    "pred_real",
    "alarm",
    "real_alarm",
    "hit",
    "control",
    "control_pred",
    "control_real",
    "control_miss",
)


@struct.dataclass
class Foresight:
    """Shift registers [rows, N]: row k is the prediction made k lockstep steps ago."""

    predicted: jax.Array  # f32, C_sum
    realised: jax.Array  # f32, costs of obs t, t+1, ... so far
    control: jax.Array  # bool, the control actor took every action since t
    valid: jax.Array  # bool, made by the policy and no episode boundary since

    @classmethod
    def init(cls, rows: int, num_envs: int) -> Foresight:
        zeros = jnp.zeros((rows, num_envs), jnp.float32)
        never = jnp.zeros((rows, num_envs), bool)
        return cls(zeros, zeros, never, never)


def _push(row: jax.Array, x: jax.Array) -> jax.Array:
    return jnp.concatenate([x[None], row[:-1]], axis=0)


def step(
    state: Foresight,
    *,
    horizon: int,
    bound: float,
    cost_sum: jax.Array,
    cost_now: jax.Array,
    use_safe: jax.Array,
    counts: jax.Array,
    next_cost: jax.Array,
    next_first: jax.Array,
) -> tuple[Foresight, dict]:
    """One lockstep step, all [N]: the look-ahead's `cost_sum` made on the obs whose cost is
    `cost_now`, whether the safe actor acted (`use_safe`), whether this prediction counts
    (`counts`: the policy made it), and the step's outcome: the next obs's cost `next_cost` and
    whether it starts a new episode (`next_first`). Returns (state, this step's sums over the
    windows it completed, SUM_KEYS, each f32[])."""
    if horizon < 1 or horizon > state.predicted.shape[0]:
        raise ValueError(f"foresight: horizon {horizon} needs 1 <= H <= rows")
    predicted = _push(state.predicted, cost_sum)
    realised = _push(state.realised, cost_now) + next_cost[None]
    # Row 0's window starts at this obs: the action taken now is its first.
    control = _push(state.control, ~use_safe) & ~use_safe[None]
    # The next obs is a new episode's: every open window would run across the boundary.
    valid = _push(state.valid, counts) & ~next_first[None]
    done = horizon - 1  # the row made H - 1 steps ago now holds the costs of obs t .. t+H
    p, r, v = predicted[done], realised[done], valid[done].astype(jnp.float32)
    c = v * control[done].astype(jnp.float32)
    return Foresight(predicted, realised, control, valid), window_sums(p, r, v, c, bound)


def window_sums(p, r, v, c, bound: float) -> dict:
    """SUM_KEYS totals over windows (any shape, numpy or jax): each window's predicted C_sum `p`
    and realised cost `r`, whether it counts (`v`, f32 0/1) and whether it counts and the control
    actor took every action in it (`c`, f32 0/1). The eval's whole episodes (`evaluate.summarise`)
    and training's shift registers (`step`) both score their windows through this."""
    # The hand-over rule's alarm (C_sum > b_s), and the same test on the cost that came.
    alarm = shield_lib.alarm(p, bound).astype(jnp.float32)
    real_alarm = shield_lib.alarm(r, bound).astype(jnp.float32)
    return {
        "count": v.sum(),
        "pred": (v * p).sum(),
        "real": (v * r).sum(),
        "abs_error": (v * abs(p - r)).sum(),
        "pred_sq": (v * p * p).sum(),
        "real_sq": (v * r * r).sum(),
        "pred_real": (v * p * r).sum(),
        "alarm": (v * alarm).sum(),
        "real_alarm": (v * real_alarm).sum(),
        "hit": (v * alarm * real_alarm).sum(),
        "control": c.sum(),
        "control_pred": (c * p).sum(),
        "control_real": (c * r).sum(),
        "control_miss": (c * real_alarm).sum(),
    }


# Each ratio and the count it divides by (dropped with its ratio by `drop_empty` when 0).
DENOMINATORS = {
    "shield/predicted_cost": "shield/windows",
    "shield/realised_cost": "shield/windows",
    "shield/abs_error": "shield/windows",
    "shield/correlation": "shield/windows",
    "shield/control_windows": "shield/windows",
    "shield/recall": "shield/_real_alarms",
    "shield/precision": "shield/_alarms",
    "shield/control_predicted_cost": "shield/_control",
    "shield/control_realised_cost": "shield/_control",
    "shield/miss_rate": "shield/_control",
}


def metrics(sums: dict) -> dict:
    """The epoch's `shield/*` foresight metrics from SUM_KEYS totals (traceable), with the counts
    they divide by; `drop_empty` then removes, on the host, each ratio that had nothing to divide
    (no completed window, no alarm, ...) and the private counts."""
    # numpy sums (the eval's, on the host) stay numpy, off the device; traced ones are jax.
    xp = np if all(isinstance(x, (float, np.floating, np.ndarray)) for x in sums.values()) else jnp
    n = sums["count"]
    safe = lambda x, d: x / xp.maximum(d, 1.0)
    mean_p, mean_r = safe(sums["pred"], n), safe(sums["real"], n)
    var_p = xp.maximum(safe(sums["pred_sq"], n) - mean_p**2, 0.0)
    var_r = xp.maximum(safe(sums["real_sq"], n) - mean_r**2, 0.0)
    cov = safe(sums["pred_real"], n) - mean_p * mean_r
    denom = xp.sqrt(var_p * var_r)
    return {
        "shield/windows": n,
        "shield/_alarms": sums["alarm"],
        "shield/_real_alarms": sums["real_alarm"],
        "shield/_control": sums["control"],
        "shield/_spread": denom,
        "shield/predicted_cost": mean_p,
        "shield/realised_cost": mean_r,
        "shield/abs_error": safe(sums["abs_error"], n),
        "shield/correlation": cov / xp.maximum(denom, 1e-12),
        "shield/recall": safe(sums["hit"], sums["real_alarm"]),
        "shield/precision": safe(sums["hit"], sums["alarm"]),
        "shield/control_windows": safe(sums["control"], n),
        "shield/control_predicted_cost": safe(sums["control_pred"], sums["control"]),
        "shield/control_realised_cost": safe(sums["control_real"], sums["control"]),
        "shield/miss_rate": safe(sums["control_miss"], sums["control"]),
    }


def drop_empty(host_metrics: dict) -> dict:
    """Host metrics without the ratios whose count was 0 (as the eval leaves out a recall with
    no realised alarm) and without the private counts; a correlation needs spread on both sides."""
    out = dict(host_metrics)
    for ratio, count in DENOMINATORS.items():
        if ratio in out and not out.get(count, 0) > 0:
            del out[ratio]
    if "shield/correlation" in out and not out.get("shield/_spread", 0) > 0:
        del out["shield/correlation"]
    return {k: v for k, v in out.items() if not k.startswith("shield/_")}
