"""experiments.evaluate.summarise (eval metrics from recorded steps, by hand); plot labels."""

import numpy as np

from experiments.evaluate import EvalStep, summarise


def _round(cost, use_safe, final):
    cost, use_safe = np.asarray(cost, np.float32), np.asarray(use_safe, bool)
    zeros = np.zeros_like(cost)
    step = EvalStep(zeros, cost, use_safe, zeros, None, None, None)
    return step, np.asarray(final, np.float32)


def test_cost_split_by_who_acted_and_handovers():
    # 2 episodes (columns) of 4 steps. costs[t + 1] follows action t; the recorded `cost` is that
    # of the obs acted on (t), the final cost that of the last obs.
    cost = [[0, 0], [1, 0], [0, 1], [1, 1]]  # obs 0..3
    use_safe = [[0, 1], [1, 1], [1, 0], [0, 1]]  # actions 0..3
    final = [1, 0]  # obs 4
    metrics = summarise([_round(cost, use_safe, final)], horizon=2, threshold=0.5, shield=True)
    # episode 0: costs after actions 0..3 = 1, 0, 1, 1; safe acted at 1, 2 -> 0 + 1 = 1 under the
    # safe actor, 1 + 1 = 2 under control. Episode 1: 0, 1, 1, 0; safe at 0, 1, 3 -> 1; control 1.
    assert metrics["eval/cost"] == 2.5
    assert metrics["eval/cost_safe_acting"] == 1.0
    assert metrics["eval/cost_control_acting"] == 1.5
    # hand-overs: episode 0 one (at 1), episode 1 two (at 0 and at 3).
    assert metrics["eval/handovers"] == 1.5
    assert metrics["eval/safe_frac"] == 5 / 8


def test_forced_hand_overs_count_steps_whose_own_predicted_cost_is_over_the_bound():
    cost, use_safe, final = [[0, 0], [1, 0]], [[0, 1], [1, 1]], [0, 0]
    step, final = _round(cost, use_safe, final)
    step = step._replace(cost_now=np.array([[0.2, 0.7], [0.5, 0.4]], np.float32))
    metrics = summarise([(step, final)], horizon=1, threshold=0.5, shield=True)
    # Over the bound (strictly, as the hand-over rule): 0.7 only, 1 of 4 steps.
    assert metrics["eval/shield/forced_frac"] == 0.25
    assert "eval/shield/forced_frac" not in summarise(
        [_round(cost, use_safe, [0, 0])], horizon=1, threshold=0.5, shield=True
    )


def test_no_shield_metrics_without_a_shield():
    cost, use_safe, final = [[0], [1]], [[0], [0]], [1]
    metrics = summarise([_round(cost, use_safe, final)], horizon=1, threshold=0.5, shield=False)
    assert metrics["eval/cost"] == 2.0
    assert not any(k.startswith("eval/shield/") or "acting" in k for k in metrics)


def test_long_run_names_wrap_in_the_legend():
    from experiments.plot import LABEL_WIDTH, run_label

    assert run_label("runs/shield_rc/") == "shield_rc"
    long = "car_circle1_shield_agent-world_model-decoder_upsample_matmul-agent-scan_unroll_2_b64"
    lines = run_label(f"/tmp/runs/{long}").split("\n")
    assert len(lines) > 1 and all(len(line) <= LABEL_WIDTH for line in lines)
    assert "".join(lines).replace(" ", "") == long.replace(" ", "")
