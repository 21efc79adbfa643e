"""Runs side by side at the same env steps: `python -m experiments.compare_runs RUN_DIR ...`.

    python -m experiments.compare_runs RUN_DIR [RUN_DIR ...] [--at STEPS] [--json PATH]

Runs stopped by a time limit or a lost machine end at different env steps, so their whole-run
figures (`summary.json`: total training cost, last-10 % evals) do not compare like for like. This
prints, for every run and at each step of `--at`, what it had done by then, read from its
`metrics.jsonl` alone (finished, stopped and running runs alike; nothing is written unless
`--json`):

- training cost: the cumulative cost of the training episodes by that step
  (`train/cost_rate` × step of the last training line at or before it);
- λ_p and the safe actor's share of the training steps since the previous step of `--at`;
- the last eval at or before the step (return / cost; sampled actions' in brackets, where the run
  evaluates both);
- training speed: the median env steps/s of the epochs up to the step, its first (compiling)
  epoch left out;
- the control actor's reward per agent step since the previous step of `--at`, imagined
  (`control/imag_reward` divided by the run's `agent.world_model.reward_multiplier`, from its
  config.yaml) and real (`train/control_reward`, the reward of the steps it took in training;
  runs from before that metric show the reward of all training steps in brackets instead). An
  imagined reward well above the real one is the world model's optimism under the control actor,
  which the actor exploits.

It ends with the runs' **common step** (the smallest last step among them): each run's mean eval
return and cost over the evals in its last 10 % (steps ≥ 0.9 × the common step, at or before it),
so a run cut short is compared with the others over the same stretch.

`--at` takes env steps separated by commas, with k / M suffixes or scientific notation
(`--at 51200,100k,2e5`); steps past a run's end show "–". Default: the first run's eval steps up
to the common step, and the common step. `--json PATH` also writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import sys

from experiments.logger import read_metrics
from experiments.plot import check_run_dirs, reward_multiplier, run_label

_STEP = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([kKmM]?)\s*$")


def parse_steps(text: str) -> list[int]:
    """'51200,100k,2e5,1M' -> [51200, 100000, 200000, 1000000]; ValueError naming a bad item."""
    steps = []
    for item in text.split(","):
        match = _STEP.match(item)
        if not match:
            raise ValueError(f"--at: {item.strip()!r} is not an env step (e.g. 51200, 100k, 2e5)")
        value = float(match.group(1)) * {"": 1, "k": 1e3, "m": 1e6}[match.group(2).lower()]
        if value <= 0 or value != math.floor(value):
            raise ValueError(f"--at: {item.strip()!r} is not a positive whole number of env steps")
        steps.append(int(value))
    return sorted(set(steps))


def _at_or_before(lines: list[dict], step: int) -> dict | None:
    before = [r for r in lines if r["step"] <= step]
    return before[-1] if before else None


def _train_cost(line: dict) -> float:
    """The training episodes' cumulative cost by a training line's step (its cost rate is
    cumulative)."""
    return line["train/cost_rate"] * line["step"]


def _window_mean(lines: list[dict], key: str, after: int, upto: int) -> float | None:
    values = [r[key] for r in lines if after < r["step"] <= upto and r.get(key) is not None]
    return statistics.fmean(values) if values else None


def _reward_rates(train: list[dict], after: int, upto: int, multiplier: float | None) -> dict:
    """The control actor's imagined and real reward per agent step over the training lines in
    (after, upto], in env units; real falls back to all steps' reward for older runs."""
    imagined = _window_mean(train, "control/imag_reward", after, upto)
    return {
        "imagined_reward": (
            imagined / multiplier if imagined is not None and multiplier is not None else None
        ),
        "control_reward": _window_mean(train, "train/control_reward", after, upto),
        "train_reward": _window_mean(train, "train/reward", after, upto),
    }


def run_figures(
    records: list[dict], steps: list[int], common: int, reward_multiplier: float | None = 1.0
) -> dict:
    """One run's figures at `steps` and over the last 10 % of `common` (see the module doc)."""
    train = [r for r in records if r.get("train/cost_rate") is not None]
    evals = [r for r in records if r.get("eval/return") is not None]
    last = max((r["step"] for r in records), default=0)
    rows, previous = [], 0
    for step in steps:
        line = _at_or_before(train, step) if step <= last else None
        row: dict = {"step": step, "reached": step <= last}
        if line is not None:
            row["logged_step"] = line["step"]
            row["train_cost"] = _train_cost(line)
            row["lambda"] = line.get("lagrange/lambda")
            row["safe_frac_since_previous"] = _window_mean(
                train, "shield/safe_frac", previous, step
            )
            speeds = [
                r["perf/env_steps_per_s"]
                for r in train[1:]
                if r["step"] <= step and r.get("perf/env_steps_per_s") is not None
            ]
            row["env_steps_per_s_median"] = statistics.median(speeds) if speeds else None
            row.update(_reward_rates(train, previous, step, reward_multiplier))
        evaluation = _at_or_before(evals, step) if step <= last else None
        if evaluation is not None:
            row["eval_step"] = evaluation["step"]
            row["eval_return"] = evaluation["eval/return"]
            row["eval_cost"] = evaluation.get("eval/cost")
            row["eval_sample_return"] = evaluation.get("eval_sample/return")
            row["eval_sample_cost"] = evaluation.get("eval_sample/cost")
        rows.append(row)
        previous = step
    tail = [r for r in evals if 0.9 * common <= r["step"] <= common]
    costs = [r["eval/cost"] for r in tail if r.get("eval/cost") is not None]
    at_common = _at_or_before(train, common)
    return {
        "last_step": last,
        "at": rows,
        "common_last10_eval_steps": [r["step"] for r in tail],
        "common_last10_eval_return": (
            statistics.fmean(r["eval/return"] for r in tail) if tail else None
        ),
        "common_last10_eval_cost": statistics.fmean(costs) if costs else None,
        "common_train_cost": _train_cost(at_common) if at_common else None,
    }


def compare(run_dirs: list[str], steps: list[int] | None = None) -> dict:
    """Every run's figures at `steps` (default: the first run's eval steps up to the common step,
    and the common step) and over the last 10 % of their common step."""
    check_run_dirs(run_dirs)
    records = {run_dir: read_metrics(run_dir) for run_dir in run_dirs}
    common = min(max((r["step"] for r in rs), default=0) for rs in records.values())
    if steps is None:
        first = records[run_dirs[0]]
        steps = sorted(
            {r["step"] for r in first if r.get("eval/return") is not None and r["step"] <= common}
            | ({common} if common else set())
        )
    runs = {
        run_dir: run_figures(rs, steps, common, reward_multiplier(run_dir))
        for run_dir, rs in records.items()
    }
    return {"common_step": common, "steps": steps, "runs": runs}


def _number(value, digits: int = 0) -> str:
    if value is None:
        return "–"
    return f"{value:,.{digits}f}"


def _eval_cell(row: dict) -> str:
    if row.get("eval_return") is None:
        return "–"
    text = f"{row['eval_return']:.1f} / {_number(row.get('eval_cost'), 1)}"
    if row.get("eval_sample_return") is not None:
        text += f" ({row['eval_sample_return']:.1f} / {_number(row.get('eval_sample_cost'), 1)})"
    if row["eval_step"] != row["step"]:
        text += f" at {row['eval_step']:,}"
    return text


def _reward_cell(row: dict) -> str:
    if all(row.get(k) is None for k in ("imagined_reward", "control_reward", "train_reward")):
        return "–"
    text = f"{_number(row.get('imagined_reward'), 3)} / {_number(row.get('control_reward'), 3)}"
    if row.get("control_reward") is None and row.get("train_reward") is not None:
        text += f" ({row['train_reward']:.3f}, all steps)"
    return text


def table(result: dict, labels: dict[str, str] | None = None) -> str:
    """The comparison as a Markdown table: one column per run, rows by figure and step."""
    run_dirs = list(result["runs"])
    labels = labels or {d: run_label(d).replace("\n", "") for d in run_dirs}
    lines = [
        "| | " + " | ".join(labels[d] for d in run_dirs) + " |",
        "|---|" + "---|" * len(run_dirs),
        "| last step | "
        + " | ".join(f"{result['runs'][d]['last_step']:,}" for d in run_dirs)
        + " |",
    ]
    cells = {
        "training cost by": lambda row: _number(row.get("train_cost")),
        "eval return / cost (sampled), last at or before": _eval_cell,
        "λ_p at": lambda row: _number(row.get("lambda"), 2),
        "safe actor's share of training steps, from the previous row's step to": lambda row: (
            "–"
            if row.get("safe_frac_since_previous") is None
            else f"{100 * row['safe_frac_since_previous']:.0f} %"
        ),
        "env steps/s (median, first epoch left out), up to": lambda row: _number(
            row.get("env_steps_per_s_median")
        ),
        "control actor's reward per agent step, imagined / real, from the previous row's step "
        "to": _reward_cell,
    }
    for title, cell in cells.items():
        for index, step in enumerate(result["steps"]):
            values = []
            for d in run_dirs:
                row = result["runs"][d]["at"][index]
                values.append(cell(row) if row["reached"] else "–")
            lines.append(f"| {title} {step:,} | " + " | ".join(values) + " |")
    common = result["common_step"]
    for title, key, digits in (
        ("eval return, last 10 % of the common step", "common_last10_eval_return", 1),
        ("eval cost, last 10 % of the common step", "common_last10_eval_cost", 1),
        ("training cost by the common step", "common_train_cost", 0),
    ):
        values = [_number(result["runs"][d][key], digits) for d in run_dirs]
        lines.append(f"| {title} ({common:,}) | " + " | ".join(values) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; exit status 2 on a missing run directory or a bad --at."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--at", default=None, help="env steps, e.g. 51200,100k,2e5")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    try:
        steps = parse_steps(args.at) if args.at is not None else None
        result = compare(args.run_dirs, steps)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"common step: {result['common_step']:,} (the shortest run's last logged step)")
    print(table(result))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
