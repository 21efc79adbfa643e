"""experiments.compare_runs: runs of different lengths compared at the same env steps."""

import json
import os

import pytest

from experiments import compare_runs


def _write_run(path, last, cost_per_step, eval_every, speed=100.0, sampled=False):
    """A metrics.jsonl as train writes it: a training line every 1,000 env steps (cumulative
    cost rate, λ_p, safe share, speed; the first epoch slow) and an eval every `eval_every`."""
    os.makedirs(path)
    lines = []
    for step in range(1000, last + 1, 1000):
        lines.append(
            {
                "step": step,
                "train/cost_rate": cost_per_step(step) / step,
                "lagrange/lambda": step / 1000.0,
                "shield/safe_frac": 0.25 if step <= 2000 else 0.75,
                "perf/env_steps_per_s": 1.0 if step == 1000 else speed + step / 1000.0,
            }
        )
        if step % eval_every == 0:
            record = {"step": step, "eval/return": step / 100.0, "eval/cost": 1.0}
            if sampled:
                record.update({"eval_sample/return": step / 200.0, "eval_sample/cost": 2.0})
            lines.append(record)
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps(line) + "\n" for line in lines)
    return str(path)


def test_parse_steps_reads_suffixes_and_names_bad_items():
    assert compare_runs.parse_steps("51200, 100k,2e5,1M,100k") == [
        51200,
        100000,
        200000,
        1000000,
    ]
    assert compare_runs.parse_steps("1.5k") == [1500]
    for bad in ("10x", "", "-5", "0.5", "1e-4k"):
        with pytest.raises(ValueError, match="--at"):
            compare_runs.parse_steps(bad)


def test_compare_aligns_runs_of_different_lengths(tmp_path):
    short = _write_run(tmp_path / "short", 5000, lambda s: 2.0 * s, 2000, sampled=True)
    long = _write_run(tmp_path / "long", 10000, lambda s: float(s), 2000)
    result = compare_runs.compare([short, long], [2500, 5000, 8000])
    assert result["common_step"] == 5000
    s_rows, l_rows = result["runs"][short]["at"], result["runs"][long]["at"]
    # Training cost from the last training line at or before each step: 2,000 and 5,000.
    assert s_rows[0]["train_cost"] == pytest.approx(4000.0)
    assert l_rows[0]["train_cost"] == pytest.approx(2000.0)
    assert s_rows[1]["train_cost"] == pytest.approx(10000.0)
    assert s_rows[0]["logged_step"] == 2000 and s_rows[0]["lambda"] == 2.0
    # The last eval at or before the step, sampled actions' where the run has them.
    assert (s_rows[0]["eval_step"], s_rows[0]["eval_return"]) == (2000, 20.0)
    assert s_rows[0]["eval_sample_return"] == 10.0 and l_rows[0]["eval_sample_return"] is None
    assert s_rows[1]["eval_step"] == 4000
    # The safe share is over the window since the previous step; the first epoch's speed is
    # left out of the median.
    assert s_rows[0]["safe_frac_since_previous"] == pytest.approx(0.25)
    assert s_rows[1]["safe_frac_since_previous"] == pytest.approx(0.75)
    assert s_rows[0]["env_steps_per_s_median"] == pytest.approx(102.0)
    # Past its end a run has nothing; the other still does.
    assert not s_rows[2]["reached"] and "train_cost" not in s_rows[2]
    assert l_rows[2]["train_cost"] == pytest.approx(8000.0)
    # The last 10 % of the common step is 4,500–5,000, where neither run evaluated (every 2,000).
    assert result["runs"][short]["common_last10_eval_return"] is None
    assert result["runs"][long]["common_train_cost"] == pytest.approx(5000.0)
    assert result["runs"][short]["common_train_cost"] == pytest.approx(10000.0)
    text = compare_runs.table(result)
    assert "| training cost by 2,500 | 4,000 | 2,000 |" in text
    assert "20.0 / 1.0 (10.0 / 2.0) at 2,000" in text
    assert "| training cost by 8,000 | – | 8,000 |" in text


def test_default_steps_are_the_first_runs_evals_up_to_the_common_step(tmp_path):
    a = _write_run(tmp_path / "a", 6000, lambda s: float(s), 1000)
    b = _write_run(tmp_path / "b", 9000, lambda s: float(s), 3000)
    result = compare_runs.compare([b, a])
    assert result["common_step"] == 6000 and result["steps"] == [3000, 6000]
    tail = result["runs"][a]
    assert tail["common_last10_eval_steps"] == [6000]
    assert tail["common_last10_eval_return"] == pytest.approx(60.0)
    assert tail["common_last10_eval_cost"] == pytest.approx(1.0)


def test_cli_prints_the_table_writes_json_and_names_errors(tmp_path, capsys):
    a = _write_run(tmp_path / "a", 4000, lambda s: float(s), 2000)
    out = tmp_path / "cmp" / "result.json"
    assert compare_runs.main([a, "--at", "2k,4k", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "common step: 4,000" in printed and "| training cost by 4,000 | 4,000 |" in printed
    assert json.load(open(out))["steps"] == [2000, 4000]
    assert compare_runs.main([a, str(tmp_path / "missing")]) == 2
    assert "no metrics.jsonl" in capsys.readouterr().err
    assert compare_runs.main([a, "--at", "soon"]) == 2
    assert "'soon' is not an env step" in capsys.readouterr().err


def test_reward_rates_divide_the_imagined_reward_by_the_runs_multiplier(tmp_path):
    new, old = tmp_path / "new", tmp_path / "old"
    for path, extra in ((new, {"train/control_reward": 0.05}), (old, {})):
        os.makedirs(path)
        lines = [
            {
                "step": s,
                "train/cost_rate": 0.0,
                "control/imag_reward": 1.0 + s / 1000,
                "train/reward": 0.02,
                **extra,
            }
            for s in (1000, 2000, 3000)
        ]
        with open(path / "metrics.jsonl", "w") as f:
            f.writelines(json.dumps(line) + "\n" for line in lines)
    with open(new / "config.yaml", "w") as f:
        f.write("agent:\n  world_model:\n    reward_multiplier: 10.0\n")
    result = compare_runs.compare([str(new), str(old)], [1000, 3000])
    first, second = result["runs"][str(new)]["at"]
    # 2.0 / 10 over (0, 1000]; over (1000, 3000] the mean of 3.0 and 4.0, over 10.
    assert first["imagined_reward"] == pytest.approx(0.2)
    assert second["imagined_reward"] == pytest.approx(0.35)
    assert second["control_reward"] == pytest.approx(0.05)
    # Without a config.yaml the multiplier is unknown; without train/control_reward, all steps'.
    old_row = result["runs"][str(old)]["at"][1]
    assert old_row["imagined_reward"] is None and old_row["control_reward"] is None
    text = compare_runs.table(result)
    assert "0.350 / 0.050" in text and "– / – (0.020, all steps)" in text
