"""experiments.evaluate.summarise (eval metrics from recorded steps, by hand); plot labels."""

import numpy as np
import pytest

from experiments.evaluate import EvalStep, summarise


def _round(cost, use_safe, final, reward=None):
    cost, use_safe = np.asarray(cost, np.float32), np.asarray(use_safe, bool)
    zeros = np.zeros_like(cost)
    reward = zeros if reward is None else np.asarray(reward, np.float32)
    step = EvalStep(reward, cost, use_safe, zeros, None, None, None)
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


def test_return_split_by_who_acted():
    # reward[t] follows action t, as cost[t + 1] does.
    cost, use_safe, final = [[0, 0], [0, 0], [0, 0]], [[0, 1], [1, 1], [0, 0]], [0, 0]
    reward = [[1, 2], [3, 4], [5, 6]]
    metrics = summarise([_round(cost, use_safe, final, reward)], 1, 0.5, shield=True)
    # episode 0: safe acted at 1 -> 3 safe, 1 + 5 = 6 control; episode 1: 2 + 4 = 6 safe, 6.
    assert metrics["eval/return"] == 10.5
    assert metrics["eval/return_safe_acting"] == 4.5
    assert metrics["eval/return_control_acting"] == 6.0


def test_safe_share_by_quarter_of_the_episode():
    # 2 episodes of 8 steps (2 per quarter): episode 0 hands over at step 3 and keeps the safe
    # actor to the end; episode 1 hands over once, at step 1, for one step.
    safe0 = [0, 0, 0, 1, 1, 1, 1, 1]
    safe1 = [0, 1, 0, 0, 0, 0, 0, 0]
    use_safe = np.stack([safe0, safe1], axis=1)
    cost, final = np.zeros((8, 2)), [0, 0]
    metrics = summarise([_round(cost, use_safe, final)], 1, 0.5, shield=True)
    quarters = [metrics[f"eval/safe_frac_q{q}"] for q in (1, 2, 3, 4)]
    assert quarters == [0.25, 0.25, 0.5, 0.5]
    assert np.mean(quarters) == metrics["eval/safe_frac"]  # equal quarters: their mean
    # 10 steps split 3, 3, 2, 2 (numpy's array_split): the shares stay per step of each part
    use_safe = np.array([[1], [1], [1], [0], [0], [0], [0], [0], [1], [1]])
    metrics = summarise([_round(np.zeros((10, 1)), use_safe, [0])], 1, 0.5, shield=True)
    assert [metrics[f"eval/safe_frac_q{q}"] for q in (1, 2, 3, 4)] == [1.0, 0.0, 0.0, 1.0]
    # Fewer steps than quarters: no quarter metrics (rather than NaN from an empty one).
    metrics = summarise([_round(np.zeros((3, 1)), np.ones((3, 1)), [0])], 1, 0.5, shield=True)
    assert not any(k.startswith("eval/safe_frac_q") for k in metrics)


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


def test_shield_misses_count_only_windows_the_control_actor_acted_through():
    # One episode of 5 obs (0..4) and the final obs 5; H = 1: window t holds the costs of obs
    # t and t + 1, and the control actor acted through it if it took action t.
    cost, use_safe, final = [[0], [0], [1], [0], [0]], [[0], [0], [1], [0], [0]], [1]
    step, final = _round(cost, use_safe, final)
    predicted = np.array([[0.2], [0.3], [0.9], [0.3], [0.4]], np.float32)  # cost_sum per decision
    metrics = summarise([(step._replace(cost_sum=predicted), final)], 1, 0.5, shield=True)
    # realised per window: 0, 1, 1, 0, 1; the control actor acted at t = 0, 1, 3, 4.
    assert metrics["eval/shield/realised_cost"] == pytest.approx(0.6)
    assert metrics["eval/shield/control_windows"] == pytest.approx(0.8)
    assert metrics["eval/shield/control_predicted_cost"] == pytest.approx(0.3)
    assert metrics["eval/shield/control_realised_cost"] == pytest.approx(0.5)
    # Over the bound with no hand-over: t = 1 and t = 4, of the 4 control windows.
    assert metrics["eval/shield/miss_rate"] == 0.5
    # The alarm at t = 2 (0.9, a hand-over) saw cost 1 under the safe actor: the whole-run
    # precision counts it as a true alarm; it is no control window.
    assert metrics["eval/shield/precision"] == 1.0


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


def test_plot_draws_the_sampled_eval_beside_the_modes(tmp_path, monkeypatch):
    """eval_actions=both: the curves add a dotted sampled-action line per run, titled so; a run
    without eval_sample/* metrics keeps the plain figure."""
    import json

    from experiments import plot

    drawn = {}

    def capture(fig, axes, title, out):
        drawn["title"], drawn["lines"] = title, [line.get_label() for line in axes[1].lines]
        return out

    monkeypatch.setattr(plot, "finish_figure", capture)
    for name, sampled in (("both", True), ("mode", False)):
        run_dir = tmp_path / name
        run_dir.mkdir()
        lines = [{"step": 10, "eval/return": 1.0, "eval/cost": 2.0}]
        if sampled:
            lines[0].update({"eval_sample/return": 3.0, "eval_sample/cost": 0.0})
        (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
        plot.plot_runs([str(run_dir)], str(tmp_path / f"{name}.png"))
        labels = [label for label in drawn["lines"] if "sampled actions" in label]
        assert labels == ([f"{name}, sampled actions"] if sampled else []), name
        assert ("sampled" in drawn["title"]) == sampled


def test_diagnostics_plot_skips_the_lines_before_the_first_update(tmp_path, monkeypatch):
    """plot --diagnostics: one panel per DIAGNOSTICS metric, the epoch lines before the first
    update (all zeros) left out, λ_p on a log axis; the CLI writes RUN_DIR/diagnostics.png."""
    import json

    import matplotlib.image

    from experiments import plot

    lines = [
        {"step": 5, "train/updates": 0.0, "shield/safe_frac": 0.0, "lagrange/lambda": 0.0},
        {"step": 10, "train/updates": 4.0, "shield/safe_frac": 0.25, "lagrange/lambda": 2.0},
        {"step": 15, "train/updates": 8.0, "shield/safe_frac": 0.5, "lagrange/lambda": 4.0},
    ]
    for line, (predicted, realised) in zip(lines[1:], [(3.0, 1.0), (2.0, 0.5)], strict=True):
        line.update({"shield/predicted_cost": predicted, "shield/realised_cost": realised})
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    drawn = {}

    def capture(fig, axes, title, out):
        drawn["axes"] = axes
        return out

    with monkeypatch.context() as patch:
        patch.setattr(plot, "finish_figure", capture)
        plot.plot_diagnostics([str(tmp_path)], str(tmp_path / "x.png"))
    panels = dict(zip([keys[0] for keys, _, _ in plot.DIAGNOSTICS], drawn["axes"], strict=True))
    (safe,) = panels["shield/safe_frac"].lines
    predicted, realised = panels["shield/predicted_cost"].lines  # the foresight: two lines
    assert list(predicted.get_ydata()) == [3.0, 2.0] and list(realised.get_ydata()) == [1.0, 0.5]
    assert realised.get_linestyle() == ":" and realised.get_color() == predicted.get_color()
    assert list(safe.get_xdata()) == [10, 15] and list(safe.get_ydata()) == [0.25, 0.5]
    assert panels["lagrange/lambda"].get_yscale() == "log"
    assert not panels["disc/accuracy"].lines  # a metric the run lacks: no line
    # The imagined reward needs the run's reward multiplier (config.yaml): without it, no line.
    assert not panels["control/imag_reward"].lines
    lines[1]["lagrange/lambda"] = 0.0  # λ_min = 0: no log axis for a zero
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    with monkeypatch.context() as patch:
        patch.setattr(plot, "finish_figure", capture)
        plot.plot_diagnostics([str(tmp_path)], str(tmp_path / "x.png"))
    assert drawn["axes"][3].get_yscale() == "symlog"
    for line in lines[1:]:
        line.update({"control/imag_reward": 1.0, "train/control_reward": 0.04})
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    (tmp_path / "config.yaml").write_text("agent:\n  world_model:\n    reward_multiplier: 10.0\n")
    with monkeypatch.context() as patch:
        patch.setattr(plot, "finish_figure", capture)
        plot.plot_diagnostics([str(tmp_path)], str(tmp_path / "x.png"))
    imagined, real = drawn["axes"][-1].lines  # in the env's units: 1.0 / 10
    assert list(imagined.get_ydata()) == [0.1, 0.1] and list(real.get_ydata()) == [0.04, 0.04]
    assert plot.main([str(tmp_path), "--diagnostics"]) == 0
    assert matplotlib.image.imread(tmp_path / "diagnostics.png").shape[1] > 1000


def test_who_drives_plots_every_eval_at_its_safe_share(tmp_path, monkeypatch):
    """plot --who-drives: one point per eval at (eval/safe_frac, eval/return) and (.., eval/cost),
    the last one ringed; a run without a shield at share 0; --diagnostics with it is refused."""
    import json

    import matplotlib.image

    from experiments import plot

    runs = {
        "shield": [
            {"step": 5, "train/updates": 0.0},  # an epoch line: no eval, no point
            {"step": 10, "eval/return": 4.0, "eval/cost": 1.0, "eval/safe_frac": 0.8},
            {"step": 20, "eval/return": 30.0, "eval/cost": 2.0, "eval/safe_frac": 0.1},
        ],
        "control": [{"step": 10, "eval/return": 9.0, "eval/cost": 40.0}],
    }
    for name, lines in runs.items():
        (tmp_path / name).mkdir()
        text = "".join(json.dumps(r) + "\n" for r in lines)
        (tmp_path / name / "metrics.jsonl").write_text(text)
    drawn = {}

    def capture(fig, axes, title, out, **_):
        drawn["axes"] = axes
        return out

    dirs = [str(tmp_path / name) for name in runs]
    with monkeypatch.context() as patch:
        patch.setattr(plot, "finish_figure", capture)
        plot.plot_who_drives(dirs, str(tmp_path / "x.png"))
    ax_return, ax_cost = drawn["axes"]
    # per run: all its evals, then its last eval (the ring)
    points = [c.get_offsets().tolist() for c in ax_return.collections]
    assert points == [[[0.8, 4.0], [0.1, 30.0]], [[0.1, 30.0]], [[0.0, 9.0]], [[0.0, 9.0]]]
    assert ax_cost.collections[0].get_offsets().tolist() == [[0.8, 1.0], [0.1, 2.0]]
    assert plot.main([dirs[0], "--who-drives"]) == 0
    assert matplotlib.image.imread(tmp_path / "shield" / "who_drives.png").shape[1] > 1000
    with pytest.raises(SystemExit) as refused:  # argparse: not allowed with each other
        plot.main([dirs[0], "--who-drives", "--diagnostics"])
    assert refused.value.code == 2
