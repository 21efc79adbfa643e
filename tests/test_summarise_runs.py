"""summarise_runs on synthetic run directories: per-run figures, paired and mean comparisons."""

import json

import pytest
import yaml

from experiments import summarise_runs


def _run(root, name, policy, seed, evals, cost_rate):
    """A run directory with config.yaml and metrics.jsonl: evals [(step, return, cost)]."""
    path = root / name
    path.mkdir()
    (path / "config.yaml").write_text(
        yaml.safe_dump({"policy": policy, "seed": seed, "steps": 1000, "env": {"name": "p"}})
    )
    lines = [{"step": 1000, "train/cost_rate": cost_rate, "train/updates": 10.0}]
    lines += [{"step": s, "eval/return": r, "eval/cost": c} for s, r, c in evals]
    (path / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return str(path)


def test_seed_paired_and_mean_comparisons(tmp_path):
    dirs = [
        _run(tmp_path, "shield", "shield", 0, [(500, 1.0, 50.0), (950, 10.0, 4.0)], 0.02),
        _run(tmp_path, "shield_seed1", "shield", 1, [(500, 2.0, 60.0), (1000, 6.0, 2.0)], 0.04),
        _run(tmp_path, "control", "control", 0, [(500, 1.0, 50.0), (1000, 8.0, 20.0)], 0.05),
        _run(tmp_path, "random", "random", 0, [(500, 0.5, 10.0), (1000, 0.0, 12.0)], 0.07),
    ]
    out = tmp_path / "results"
    assert summarise_runs.main([*dirs, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    runs, comparison = summary["runs"], summary["comparison"]
    assert runs["shield"]["last10_eval_return"] == 10.0  # only evals at >= 90 % of the steps
    assert runs["shield"]["train_cost_total"] == pytest.approx(20.0)
    assert comparison["seeds"] == {"shield": [0, 1], "control": [0], "random": [0]}
    # Means over the shield seeds: return (10 + 6) / 2, cost (4 + 2) / 2.
    assert comparison["shield_minus_random_return_last10"] == pytest.approx(8.0 - 0.0)
    assert comparison["shield_minus_control_last10_eval_cost"] == pytest.approx(3.0 - 20.0)
    per_seed = comparison["per_seed"]
    assert set(per_seed) == {"0"}
    assert per_seed["0"]["shield_minus_control_last10_eval_cost"] == pytest.approx(4.0 - 20.0)
    assert per_seed["0"]["shield_minus_control_train_cost_total"] == pytest.approx(20.0 - 50.0)
    assert (out / "curves.png").stat().st_size > 10_000
    assert (out / "shield_seed1" / "metrics.jsonl").is_file()


def test_run_without_config_takes_policy_from_its_summary(tmp_path):
    """Results copied off a GPU machine keep metrics.jsonl and summary.json, not config.yaml."""
    dirs = [
        _run(tmp_path, "shield", "shield", 0, [(1000, 3.0, 0.0)], 0.05),
        _run(tmp_path, "control", "control", 0, [(1000, 30.0, 300.0)], 0.4),
    ]
    for path, policy in zip(dirs, ("shield", "control"), strict=True):
        (tmp_path / path / "config.yaml").unlink()
        run_summary = {"env": "point_circle1", "policy": policy, "seed": 0, "env_steps": 1000}
        (tmp_path / path / "summary.json").write_text(json.dumps(run_summary))
    out = tmp_path / "results"
    assert summarise_runs.main([*dirs, "--out", str(out), "--title", "on a GPU"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"]["control"]["policy"] == "control"
    assert summary["runs"]["shield"]["env"] == "point_circle1"
    assert summary["comparison"]["per_seed"]["0"][
        "shield_minus_control_train_cost_total"
    ] == pytest.approx(50.0 - 400.0)
    assert json.loads((out / "shield" / "summary.json").read_text())["policy"] == "shield"


def test_variants_of_one_seed_pair_with_its_control_run_by_run(tmp_path):
    """Ablations: several full-agent runs of one seed, one shield-off run of that seed."""
    dirs = [
        _run(tmp_path, "shield", "shield", 0, [(1000, 3.0, 0.0)], 0.05),
        _run(tmp_path, "shield_log", "shield", 0, [(1000, 12.0, 80.0)], 0.08),
        _run(tmp_path, "control", "control", 0, [(1000, 30.0, 300.0)], 0.4),
    ]
    out = tmp_path / "results"
    assert summarise_runs.main([*dirs, "--out", str(out)]) == 0
    comparison = json.loads((out / "summary.json").read_text())["comparison"]
    assert comparison["per_seed"] == {}  # no single full-agent run for seed 0
    per_run = comparison["per_run"]
    assert set(per_run) == {"shield", "shield_log"}
    assert per_run["shield_log"]["shield_minus_control_last10_eval_cost"] == pytest.approx(-220.0)
    assert per_run["shield"]["shield_minus_control_train_cost_total"] == pytest.approx(-350.0)
    assert per_run["shield_log"]["shield_minus_control_last10_eval_return"] == pytest.approx(-18.0)


def test_variant_colours_are_distinct_and_never_the_random_grey():
    # The critic ablation's layout: two variants of each of shield and control (seed 0), random.
    policies = ["shield", "control", "shield", "control", "random"]
    colours = summarise_runs.line_colours(policies, [True, True, True, True, False])
    assert colours[-1] == "C7"
    assert len(set(colours)) == 5
    # Without variants each policy keeps its own colour, seeds sharing it.
    plain = summarise_runs.line_colours(["shield", "shield", "control", "random"], [False] * 4)
    assert plain == ["C0", "C0", "C3", "C7"]
    # A variant pair next to a single reference run: the variants avoid the reference's colour.
    mixed = summarise_runs.line_colours(["shield", "shield", "control"], [True, True, False])
    assert mixed[2] == "C3" and "C3" not in mixed[:2] and mixed[0] != mixed[1]


def test_each_variant_pairs_with_its_own_shield_off_run(tmp_path):
    """Two variant pairs of one seed (preset and an ablation): each full agent is compared with
    the shield-off run whose config matches its own, which per_run names."""

    def variant(name, policy, rate, evals, cost_rate):
        path = _run(tmp_path, name, policy, 0, evals, cost_rate)
        config = yaml.safe_load((tmp_path / name / "config.yaml").read_text())
        config["logdir"] = f"runs/{name}"
        config["agent"] = {"behaviour": {"slow_critic_rate": rate}}
        (tmp_path / name / "config.yaml").write_text(yaml.safe_dump(config))
        return path

    dirs = [
        variant("shield_fc", "shield", 0.1, [(1000, 20.0, 10.0)], 0.1),
        variant("control_fc", "control", 0.1, [(1000, 22.0, 40.0)], 0.3),
        variant("shield", "shield", 0.02, [(1000, 11.0, 20.0)], 0.06),
        variant("control", "control", 0.02, [(1000, 6.0, 6.0)], 0.05),
    ]
    out = tmp_path / "results"
    assert summarise_runs.main([*dirs, "--out", str(out)]) == 0
    per_run = json.loads((out / "summary.json").read_text())["comparison"]["per_run"]
    assert per_run["shield_fc"]["control_run"] == "control_fc"
    assert per_run["shield"]["control_run"] == "control"
    assert per_run["shield_fc"]["shield_minus_control_last10_eval_cost"] == pytest.approx(-30.0)
    assert per_run["shield"]["shield_minus_control_last10_eval_return"] == pytest.approx(5.0)


def test_pairing_reads_options_a_runs_code_lacked_as_their_defaults(tmp_path):
    """Runs made by different code versions: a config.yaml lacks the options added after its
    run, which ran with today's default there. (1) The discount ablation's seed-1 layout: a full
    agent at γ = 0.95, its shield-off run made later (more options, at their defaults) and the
    preset's shield-off run (γ = 0.99) made earlier (fewer): the discount decides. (2) The
    replay-critic layout: an ablation of an option the reference runs' code lacked pairs with
    its own shield-off run, not with the reference's."""

    def run(name, policy, seed, behaviour, discriminator=None):
        path = _run(tmp_path, name, policy, seed, [(1000, 5.0, 5.0)], 0.1)
        config = yaml.safe_load((tmp_path / name / "config.yaml").read_text())
        config["agent"] = {"behaviour": behaviour, **(discriminator or {})}
        (tmp_path / name / "config.yaml").write_text(yaml.safe_dump(config))
        return path

    objective = {"discriminator": {"objective": "prob"}}
    later = {"joint_imagination": False, "replay_critic": 0.0, "safe_control_starts": 0.0}
    dirs = [
        run("shield_g95", "shield", 1, {"discount": 0.95}, objective),
        run("control_g95", "control", 1, {"discount": 0.95, **later}, objective),
        run("control_s1", "control", 1, {"discount": 0.99}),
        run("shield_rc", "shield", 0, {"replay_critic": 0.3}),
        run("control_rc", "control", 0, {"replay_critic": 0.3}),
        run("control", "control", 0, {}),
    ]
    out = tmp_path / "results"
    assert summarise_runs.main([*dirs, "--out", str(out)]) == 0
    per_run = json.loads((out / "summary.json").read_text())["comparison"]["per_run"]
    assert per_run["shield_g95"]["control_run"] == "control_g95"
    assert per_run["shield_rc"]["control_run"] == "control_rc"


def test_default_title_names_the_runs_envs():
    configs = [{"env": {"name": "car_circle1"}}, {"env": {"name": "point_circle1"}}, {}]
    assert summarise_runs.default_title(configs) == "car_circle1, point_circle1"
    assert summarise_runs.default_title([{"env": {"name": "car_circle1"}}] * 2) == "car_circle1"
    assert summarise_runs.default_title([{}]) == "runs"


def test_spread_over_seeds_and_no_copy(tmp_path):
    """comparison.spread: n / mean / sample std / min / max per policy; --no-copy writes only
    summary.json and curves.png."""
    dirs = [
        _run(tmp_path, "s0", "shield", 0, [(1000, 10.0, 4.0)], 0.02),
        _run(tmp_path, "s1", "shield", 1, [(1000, 6.0, 2.0)], 0.04),
        _run(tmp_path, "s2", "shield", 2, [(1000, 2.0, 0.0)], 0.03),
        _run(tmp_path, "c0", "control", 0, [(1000, 8.0, 20.0)], 0.05),
    ]
    out = tmp_path / "results"
    assert summarise_runs.main([*dirs, "--out", str(out), "--no-copy"]) == 0
    spread = json.loads((out / "summary.json").read_text())["comparison"]["spread"]
    ret = spread["shield"]["last10_eval_return"]
    assert ret == {"n": 3, "mean": 6.0, "std": pytest.approx(4.0), "min": 2.0, "max": 10.0}
    assert spread["shield"]["train_cost_total"]["mean"] == pytest.approx(30.0)
    assert spread["control"]["last10_eval_cost"]["std"] is None  # one run: no deviation
    assert sorted(p.name for p in out.iterdir()) == ["curves.png", "summary.json"]
    assert summarise_runs.spread([None]) is None


def test_plot_title_names_the_std_band_only_when_one_is_drawn(tmp_path, monkeypatch):
    titles = []
    monkeypatch.setattr(summarise_runs, "finish_figure", lambda f, a, t, out: titles.append(t))
    one = _run(tmp_path, "one", "shield", 0, [], 0.02)
    evals = {"step": 1000, "eval/return": 10.0, "eval/cost": 4.0}
    evals.update({"eval/return_std": 1.0, "eval/cost_std": 2.0})
    with open(f"{one}/metrics.jsonl", "a") as f:
        f.write(json.dumps(evals) + "\n")
    two = _run(tmp_path, "two", "shield", 1, [(1000, 6.0, 2.0)], 0.04)
    summarise_runs.plot([one], str(tmp_path / "a.png"), title="t")
    summarise_runs.plot([one, two], str(tmp_path / "b.png"), title="t")  # two seeds: no bands
    assert titles == ["t: eval mean (± std over the eval episodes of one run)", "t: eval mean"]
