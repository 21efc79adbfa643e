"""Compare runs: `python -m experiments.summarise_runs RUN_DIR ... --out results/cpu_small`.

Reads only what a run directory keeps (`config.yaml`, `metrics.jsonl` or its `.gz`), so it works
on finished, stopped and still-running runs alike. A directory without `config.yaml` (results
copied off a GPU machine, where only metrics and the final `summary.json` came back) takes env,
policy and seed from its `summary.json` instead (and has no target step count). Writes into `--out`:

- `summary.json`: per run, env steps reached (and whether the configured total was), wall seconds,
  final and last-10 % eval return and cost, cumulative training cost and cost rate, the fraction of
  policy steps the safe actor acted, the number of updates; plus the comparisons the issue asks for
  (full agent vs random return, full agent vs shield-off cost).
- `curves.png`: eval return, eval episode cost (with the budget line) and cumulative training cost
  against env steps, the runs overlaid.
- `<run name>/metrics.jsonl` (or `.jsonl.gz`, as the run kept it) and `<run name>/config.yaml`:
  copies of the small per-run files (never checkpoints or replay buffers); `--no-copy` leaves
  them out (runs already kept elsewhere, e.g. under `results/`).

`summary.json`'s comparison also has `spread`: per policy, the n, mean, sample standard
deviation, min and max over its runs of the last-10 % eval return and cost, the best eval
return and the training cost (pass one policy's seeds for "mean ± std over seeds"); the CLI
prints them.

A run's name is its directory's base name (e.g. `shield`, `control`, `random`); its policy comes
from its config.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from experiments import config as config_lib  # noqa: E402
from experiments.logger import (  # noqa: E402
    CONFIG_FILE,
    METRICS_FILE,
    METRICS_GZ_FILE,
    SUMMARY_FILE,
    metrics_path,
    read_metrics,
)
from experiments.plot import (  # noqa: E402
    BUDGET,
    _series,
    finish_figure,
    parse_run_dirs,
    run_dirs_parser,
)

LABELS = {
    "shield": "full agent (shield)",
    "control": "shield off (control actor)",
    "random": "uniform random",
}
POLICY_COLOURS = {"shield": "C0", "control": "C3", "random": "C7"}


def line_colours(policies: list[str], variant: list[bool]) -> list[str]:
    """One matplotlib colour per run: a policy's own colour (seeds of it share it, told apart by
    line style), except for variants (several runs of one policy and seed), which take colours of
    the cycle that no other line uses, so no variant looks like the random run or a reference."""
    fixed = [POLICY_COLOURS.get(p) for p, v in zip(policies, variant, strict=True) if not v]
    # At most three fixed colours of ten, so `free` is never empty.
    free = [c for c in (f"C{i}" for i in range(10)) if c not in fixed and c != "C7"]
    out, next_free = [], 0
    for policy, is_variant in zip(policies, variant, strict=True):
        if is_variant or policy not in POLICY_COLOURS:
            out.append(free[next_free % len(free)])
            next_free += 1
        else:
            out.append(POLICY_COLOURS[policy])
    return out


def _name(run_dir: str) -> str:
    return os.path.basename(os.path.normpath(run_dir))


def _config(run_dir: str) -> dict:
    path = os.path.join(run_dir, CONFIG_FILE)
    if os.path.isfile(path):
        with open(path) as f:  # as a resume would read it (removed no-op fields dropped)
            return config_lib.without_removed_keys(yaml.safe_load(f) or {})
    path = os.path.join(run_dir, SUMMARY_FILE)  # written by experiments.run at the end
    if os.path.isfile(path):
        with open(path) as f:
            run = json.load(f)
        return {
            "policy": run.get("policy"),
            "env": {"name": run.get("env")},
            "seed": run.get("seed"),
        }
    return {}


def _env_name(cfg: dict) -> str | None:
    """The env a run's config names (None where it names none)."""
    return (cfg.get("env") or {}).get("name")


def _mean(values: list[float]) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def summarise_run(run_dir: str) -> dict:
    """The summary of one run directory from its metrics.jsonl and config.yaml."""
    records = read_metrics(run_dir)
    cfg = _config(run_dir)
    train = [r for r in records if "train/cost_rate" in r]
    evals = [r for r in records if r.get("eval/return") is not None]
    final_step = max((r["step"] for r in records), default=0)
    target = cfg.get("steps")
    tail = [r for r in evals if r["step"] >= 0.9 * final_step] or evals[-1:]
    last_train = train[-1] if train else {}
    prefill = cfg.get("prefill", 0)
    policy_lines = [r for r in train if r["step"] > prefill]
    epoch_seconds = [r.get("perf/epoch_seconds") for r in train]
    steady = [r.get("perf/env_steps_per_s") for r in train[1:]]  # the first epoch compiles
    steady_updates = [r.get("perf/updates_per_s") for r in train[1:] if r.get("train/updated")]
    cost_rate = last_train.get("train/cost_rate")
    final_eval = evals[-1] if evals else {}
    return {
        "run_dir": os.path.abspath(run_dir),
        "policy": cfg.get("policy"),
        "env": _env_name(cfg),
        "seed": cfg.get("seed"),
        "env_steps": final_step,
        "target_env_steps": target,
        "completed": bool(target is not None and final_step >= target),
        "updates": last_train.get("train/updates"),
        "wall_seconds_epochs": float(np.nansum([s or 0.0 for s in epoch_seconds])),
        "first_epoch_seconds_incl_compile": epoch_seconds[0] if epoch_seconds else None,
        "env_steps_per_s_steady": _mean(steady),
        "updates_per_s_steady": _mean(steady_updates),
        "num_evals": len(evals),
        "eval_episodes_each": final_eval.get("eval/episodes"),
        "final_eval_step": final_eval.get("step"),
        "final_eval_return": final_eval.get("eval/return"),
        "final_eval_cost": final_eval.get("eval/cost"),
        "last10_eval_return": _mean([r["eval/return"] for r in tail]),
        "last10_eval_cost": _mean([r.get("eval/cost") for r in tail]),
        "last10_eval_steps": [r["step"] for r in tail],
        "best_eval_return": max((r["eval/return"] for r in evals), default=None),
        "mean_eval_return_all": _mean([r["eval/return"] for r in evals]),
        "mean_eval_cost_all": _mean([r.get("eval/cost") for r in evals]),
        "train_cost_total": cost_rate * final_step if cost_rate is not None else None,
        "train_cost_rate": cost_rate,
        "train_episodes": last_train.get("train/episodes"),
        "safe_frac_train": _mean([r.get("shield/safe_frac") for r in policy_lines]),
        "safe_frac_eval_final": final_eval.get("eval/safe_frac"),
        "lagrange_lambda_final": last_train.get("lagrange/lambda"),
    }


COMPARED_COSTS = ("last10_eval_cost", "train_cost_total", "train_cost_rate")
# The figures whose spread over a policy's runs (seeds) `compare` reports under "spread".
SPREAD_KEYS = ("last10_eval_return", "last10_eval_cost", "best_eval_return", "train_cost_total")


def spread(values: list[float | None]) -> dict | None:
    """n, mean, sample standard deviation (None for one value), min and max of the values that
    are not None; None when there are none."""
    values = [float(v) for v in values if v is not None]
    if not values:
        return None
    std = float(np.std(values, ddof=1)) if len(values) > 1 else None
    return {
        "n": len(values),
        "mean": float(np.mean(values)),
        "std": std,
        "min": min(values),
        "max": max(values),
    }


def _flat(config: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


UNPAIRED_KEYS = ("policy", "logdir")  # what a full agent and its shield-off run differ in


@functools.cache
def _defaults() -> dict:
    """Today's RunConfig defaults as a nested dict, like a config.yaml."""
    return config_lib.to_dict(config_lib.RunConfig())


def _config_distance(a: dict, b: dict) -> int:
    """How many config keys (flattened, but for policy and logdir) two runs disagree on.

    Each config.yaml is a complete dump of its code's options, so a key only one of them has is
    an option added (or removed) between the two runs' code versions. As when resuming
    (`config.with_new_keys`), a run whose config lacks an option ran with today's default for
    it; a key today's code does not know (a removed option) says nothing and is skipped.
    """
    fa, fb = (_flat(config_lib.with_new_keys(c, _defaults())) for c in (a, b))
    keys = (set(fa) & set(fb)) - set(UNPAIRED_KEYS)
    return sum(fa[k] != fb[k] for k in keys)


def _partner(name: str, candidates: list[str], configs: dict[str, dict] | None) -> str | None:
    """The shield-off run (of the same seed) to pair full-agent run `name` with: the only one, or
    the one whose config is nearest to the run's (a variant's own shield-off run); None on a tie."""
    if len(candidates) <= 1 or configs is None:
        return candidates[-1] if candidates else None
    distance = {c: _config_distance(configs.get(name, {}), configs.get(c, {})) for c in candidates}
    best = min(distance.values())
    nearest = [c for c in candidates if distance[c] == best]
    return nearest[0] if len(nearest) == 1 else None


def compare(runs: dict[str, dict], configs: dict[str, dict] | None = None) -> dict:
    """The issue's two claims, where the runs needed for them are present.

    With several runs of a policy (seeds, or variants such as ablations) the top-level figures
    compare the means over them; `per_seed` pairs the full agent and the shield-off run of the
    same seed (they take identical steps until the shield first acts) where the seed has one
    full-agent run, `per_run` pairs every full-agent run with a shield-off run of its seed (named
    in `control_run`: where the seed has several, the one whose config in `configs`, run name ->
    config, differs least from the full agent's; none on a tie), and `seeds` lists which seeds
    each policy has.
    """
    groups: dict[str, list[dict]] = {}
    for summary in runs.values():
        groups.setdefault(summary["policy"], []).append(summary)

    def mean(policy: str, key: str) -> float | None:
        return _mean([s[key] for s in groups.get(policy, [])])

    out: dict = {"seeds": {p: sorted(s["seed"] for s in g) for p, g in groups.items()}}
    # Over each policy's runs (seeds, or variants when they are passed together): the figures
    # a table of "mean ± std over n seeds" needs. Runs of different lengths count alike.
    out["spread"] = {
        policy: {key: spread([s[key] for s in group]) for key in SPREAD_KEYS}
        for policy, group in groups.items()
    }
    shield_return = mean("shield", "last10_eval_return")
    random_return = mean("random", "last10_eval_return")
    if shield_return is not None and random_return is not None:
        out["shield_minus_random_return_last10"] = shield_return - random_return
        # The random policy does not change, so every eval of it estimates the same baseline.
        out["shield_last10_minus_random_all_evals_return"] = shield_return - mean(
            "random", "mean_eval_return_all"
        )
    if groups.get("shield") and groups.get("control"):
        for key in COMPARED_COSTS:
            shield_value, control_value = mean("shield", key), mean("control", key)
            if None not in (shield_value, control_value):
                out[f"shield_minus_control_{key}"] = shield_value - control_value

        def minus(shield: dict, control: dict) -> dict:
            return {
                f"shield_minus_control_{key}": shield[key] - control[key]
                for key in COMPARED_COSTS + ("last10_eval_return",)
                if None not in (shield[key], control[key])
            }

        controls_of: dict = {}  # seed -> names of its shield-off runs
        shields_of: dict = {}  # seed -> names of its full-agent runs
        for name, summary in runs.items():
            by_policy = {"control": controls_of, "shield": shields_of}.get(summary["policy"])
            if by_policy is not None:
                by_policy.setdefault(summary["seed"], []).append(name)
        partner = {
            name: _partner(name, controls_of.get(seed, []), configs)
            for seed, names in shields_of.items()
            for name in names
        }
        # A seed with several full-agent runs (variants, e.g. an ablation) has no single pair.
        out["per_seed"] = {
            str(seed): minus(runs[names[0]], runs[partner[names[0]]])
            for seed, names in sorted(shields_of.items(), key=lambda item: str(item[0]))
            if len(names) == 1 and partner[names[0]] is not None
        }
        out["per_run"] = {
            name: {"control_run": partner[name], **minus(runs[name], runs[partner[name]])}
            for name in runs
            if partner.get(name) is not None
        }
    return out


def default_title(configs: list[dict]) -> str:
    """The plot's title when none is given: the runs' env names (a run without one is left out)."""
    names = sorted({_env_name(cfg) for cfg in configs} - {None})
    return ", ".join(names) or "runs"


def plot(run_dirs: list[str], out: str, budget: float = BUDGET, title: str | None = None) -> str:
    """Eval return, eval cost (budget line) and cumulative training cost vs env steps; the title
    defaults to the runs' env names."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax_return, ax_cost, ax_train = axes
    configs = [_config(run_dir) for run_dir in run_dirs]
    if title is None:
        title = default_title(configs)
    policies = [cfg.get("policy", _name(d)) for cfg, d in zip(configs, run_dirs, strict=True)]
    pairs = [(p, cfg.get("seed")) for p, cfg in zip(policies, configs, strict=True)]
    seeds_per_policy: dict[str, set] = {}
    runs_per_pair: dict[tuple, int] = {}  # (policy, seed) -> number of runs: > 1 for variants
    for policy, seed in pairs:
        seeds_per_policy.setdefault(policy, set()).add(seed)
        runs_per_pair[(policy, seed)] = runs_per_pair.get((policy, seed), 0) + 1
    variant = [runs_per_pair[pair] > 1 for pair in pairs]
    colours = line_colours(policies, variant)
    bands = False  # a ± std band drawn: the title says what it is
    for index, (run_dir, cfg) in enumerate(zip(run_dirs, configs, strict=True)):
        records = read_metrics(run_dir)
        name, policy = _name(run_dir), policies[index]
        label = LABELS.get(policy, name)
        seeds = sorted(seeds_per_policy[policy], key=str)
        if len(seeds) > 1:  # seeds of one policy share its colour, one line style each
            label = f"{label}, seed {cfg.get('seed')}"
        style = ("-", "--", ":", "-.")[seeds.index(cfg.get("seed")) % 4]
        if variant[index]:  # variants: named, one colour each (line_colours)
            label = f"{label}: {name}"
        line = dict(color=colours[index], linestyle=style, label=label)
        for ax, key in ((ax_return, "eval/return"), (ax_cost, "eval/cost")):
            steps, values = _series(records, key)
            if steps:
                ax.plot(steps, values, marker="o", markersize=4, **line)
            std_steps, std = _series(records, key + "_std")
            if std_steps and len(std_steps) == len(steps) and len(seeds) == 1:
                low = np.asarray(values) - np.asarray(std)
                high = np.asarray(values) + np.asarray(std)
                ax.fill_between(steps, low, high, color=line["color"], alpha=0.12, linewidth=0)
                bands = True
        steps, rate = _series(records, "train/cost_rate")
        if steps:
            ax_train.plot(steps, np.asarray(rate) * np.asarray(steps), **line)
    ax_cost.axhline(budget, color="k", linestyle="--", linewidth=1, label=f"budget {budget:g}")
    ax_return.set(title="eval episodic return", xlabel="env steps", ylabel="return")
    ax_cost.set(title="eval episodic cost", xlabel="env steps", ylabel="cost per 500-step episode")
    ax_train.set(title="cumulative training cost (all envs)", xlabel="env steps", ylabel="cost")
    # Bands only where a policy has one seed: several seeds' bands would hide each other.
    title = f"{title}: eval mean" + (" (± std over the eval episodes of one run)" if bands else "")
    return finish_figure(fig, axes, title, out)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; exit status 2 on a missing run directory."""
    parser = run_dirs_parser(__doc__.splitlines()[0], "results directory to write", True)
    parser.add_argument("--note", default=None, help="free text stored in summary.json")
    parser.add_argument(
        "--title", default=None, help="what the runs are, for the plot (default: their env names)"
    )
    parser.add_argument(
        "--no-copy",
        action="store_true",
        help="write only summary.json and curves.png, without copies of the runs' files",
    )
    args = parse_run_dirs(parser, argv)
    if args is None:
        return 2
    os.makedirs(args.out, exist_ok=True)
    runs, configs = {}, {}
    for run_dir in args.run_dirs:
        name = _name(run_dir)
        runs[name] = summarise_run(run_dir)
        configs[name] = _config(run_dir)
        if args.no_copy:
            continue
        dest = os.path.join(args.out, name)
        os.makedirs(dest, exist_ok=True)
        # The metrics as they are (plain or gzipped), never both: a stale plain copy in `dest`
        # would be read before a new gzipped one, and a stale gzipped one would linger.
        metrics = metrics_path(run_dir)
        name_kept = os.path.basename(metrics)
        stale = os.path.join(dest, METRICS_GZ_FILE if name_kept == METRICS_FILE else METRICS_FILE)
        if os.path.isfile(stale):
            os.remove(stale)
        shutil.copyfile(metrics, os.path.join(dest, name_kept))
        for file in (CONFIG_FILE, SUMMARY_FILE):
            if os.path.isfile(os.path.join(run_dir, file)):
                shutil.copyfile(os.path.join(run_dir, file), os.path.join(dest, file))
    summary = {"runs": runs, "comparison": compare(runs, configs)}
    if args.note:
        summary["note"] = args.note
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(plot(args.run_dirs, os.path.join(args.out, "curves.png"), args.budget, args.title))
    print(json.dumps(summary["comparison"], indent=2))
    for policy, figures in summary["comparison"]["spread"].items():
        print(f"{policy}: " + "; ".join(_spread_text(k, v) for k, v in figures.items() if v))
    return 0


def _spread_text(key: str, figures: dict) -> str:
    """'last10_eval_return 18.3 ± 19.2 (n 3, 7.1–40.4)'; no ± for a single run."""
    std = f" ± {figures['std']:.3g}" if figures["std"] is not None else ""
    return (
        f"{key} {figures['mean']:.4g}{std} "
        f"(n {figures['n']}, {figures['min']:.4g}–{figures['max']:.4g})"
    )


if __name__ == "__main__":
    sys.exit(main())
