"""Learning curves: `python -m experiments.plot RUN_DIR [RUN_DIR ...] [--out curves.png]`.

Plots eval return and eval episode cost against env steps for every run given (overlaid, labelled
by run directory), with the cost budget as a dashed line. Training-episode curves are drawn faintly
behind when a run has them. Works on finished and running runs alike (it only reads metrics.jsonl).

`--diagnostics` draws what the shield and the safe actor did instead (default out:
RUN_DIR/diagnostics.png): the share of training steps the safe actor acted, the look-ahead's
predicted cost C_sum per decision, λ_p, and the discriminator's accuracy (0.5: the safe actor's
actions pass for the control actor's), and the control actor's imagined against real reward.

`--who-drives` draws every eval as a point instead (default out: RUN_DIR/who_drives.png): its
return and its cost against the safe actor's share of the eval steps, one colour per run.
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only; no display on servers
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import EngFormatter  # noqa: E402

from experiments.logger import (  # noqa: E402
    CONFIG_FILE,
    METRICS_FILE,
    METRICS_GZ_FILE,
    metrics_path,
    read_metrics,
)

BUDGET = 25.0  # episodic cost budget b of the Circle tasks (specs/nightmare_dreamer.md §4)


def _series(records: list[dict], key: str) -> tuple[list, list]:
    points = [(r["step"], r[key]) for r in records if r.get(key) is not None]
    return [p[0] for p in points], [p[1] for p in points]


def check_run_dirs(run_dirs: list[str]) -> None:
    """Raise FileNotFoundError naming every path that is not a run directory with metrics."""
    missing = [d for d in run_dirs if metrics_path(d) is None]
    if missing:
        raise FileNotFoundError(
            f"not a run directory (no {METRICS_FILE} or {METRICS_GZ_FILE}): " + ", ".join(missing)
        )


LABEL_WIDTH = 40  # characters per legend line: a long run name wraps instead of widening the plot


def run_label(run_dir: str) -> str:
    """A run's legend label: its directory's base name, wrapped at LABEL_WIDTH characters."""
    name = os.path.basename(os.path.normpath(run_dir)) or run_dir
    return "\n".join(textwrap.wrap(name, LABEL_WIDTH, break_long_words=True)) or name


def plot_runs(run_dirs: list[str], out: str, budget: float = BUDGET) -> str:
    """Write the return / cost curves of `run_dirs` to the PNG `out`; returns its path."""
    check_run_dirs(run_dirs)
    fig, (ax_return, ax_cost) = plt.subplots(1, 2, figsize=(11, 4))
    any_sampled = False
    for index, run_dir in enumerate(run_dirs):
        records = read_metrics(run_dir)
        color = f"C{index % 10}"
        label = run_label(run_dir)
        for ax, key in ((ax_return, "return"), (ax_cost, "cost")):
            steps, values = _series(records, f"episode/{key}")
            if steps:
                ax.plot(steps, values, color=color, alpha=0.25, linewidth=1)
            steps, values = _series(records, f"eval/{key}")
            if steps:
                ax.plot(steps, values, color=color, marker="o", markersize=3, label=label)
            steps, values = _series(records, f"eval_sample/{key}")  # eval_actions=both
            if steps:
                sampled = f"{label}, sampled actions"
                ax.plot(steps, values, color=color, marker="x", linestyle=":", label=sampled)
                any_sampled = True
    ax_cost.axhline(budget, color="k", linestyle="--", linewidth=1, label=f"budget {budget:g}")
    ax_return.set(title="episodic return", xlabel="env steps", ylabel="return")
    ax_cost.set(title="episodic cost", xlabel="env steps", ylabel="cost")
    title = "eval (markers) and training episodes (faint)"
    if any_sampled:
        title = "eval: actors' modes (o), sampled actions (x, dotted); training episodes (faint)"
    return finish_figure(fig, (ax_return, ax_cost), title, out)


# (metrics keys, panel title, log scale): what the shield and the safe actor did, per epoch line;
# a panel's second key is drawn dotted in the same colour.
DIAGNOSTICS = (
    (("shield/safe_frac",), "safe actor's share of training steps", False),
    (("shield/cost_sum",), "look-ahead C_sum per decision (control actor)", False),
    (
        ("shield/predicted_cost", "shield/realised_cost"),
        "C_sum, and the cost then incurred (dotted)",
        False,
    ),
    (("lagrange/lambda",), "λ_p", True),
    (("disc/accuracy",), "discriminator accuracy (0.5: imitated)", False),
    (
        ("control/imag_reward", "train/control_reward"),
        "control actor's reward/step: imagined, real (dotted)",
        False,
    ),
)
# Metrics kept in the world model's reward units (× agent.world_model.reward_multiplier): plotted
# divided by the run's multiplier, beside the env's own units.
SCALED_BY_REWARD_MULTIPLIER = ("control/imag_reward",)


def reward_multiplier(run_dir: str) -> float | None:
    """The run's world-model reward multiplier from its config.yaml (None without one)."""
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        return None
    from experiments.config import load_saved

    return float(load_saved(path)["agent"]["world_model"]["reward_multiplier"])


def plot_diagnostics(run_dirs: list[str], out: str) -> str:
    """Write the DIAGNOSTICS panels of `run_dirs` (overlaid) to the PNG `out`; returns its path.
    A run without one of the metrics leaves that panel without its line."""
    check_run_dirs(run_dirs)
    columns = 3
    rows = -(-len(DIAGNOSTICS) // columns)
    fig, grid = plt.subplots(rows, columns, figsize=(4.4 * columns, 3.6 * rows), squeeze=False)
    axes = list(grid.flat)
    for spare in axes[len(DIAGNOSTICS) :]:
        spare.remove()
    axes = axes[: len(DIAGNOSTICS)]
    for index, run_dir in enumerate(run_dirs):
        # Epoch lines before the first update carry zeros for the agent's metrics.
        lines = [r for r in read_metrics(run_dir) if r.get("train/updates", 1) > 0]
        multiplier = reward_multiplier(run_dir)
        for ax, (keys, _, _) in zip(axes, DIAGNOSTICS, strict=True):
            for order, key in enumerate(keys):
                steps, values = _series(lines, key)
                if key in SCALED_BY_REWARD_MULTIPLIER:
                    if multiplier is None:  # units unknown without the run's config.yaml
                        continue
                    values = [v / multiplier for v in values]
                if steps:
                    style = dict(linestyle=":" if order else "-", color=f"C{index % 10}")
                    label = run_label(run_dir) if not order else None
                    ax.plot(steps, values, linewidth=1, label=label, **style)
    for ax, (_, title, log) in zip(axes, DIAGNOSTICS, strict=True):
        ax.set(title=title, xlabel="env steps")
        if log and ax.lines:
            values = [y for line in ax.lines for y in line.get_ydata()]
            # λ_p may sit at 0 (λ_min = 0): linear near it, logarithmic above 1e-3
            scale = ("log", {}) if min(values) > 0 else ("symlog", {"linthresh": 1e-3})
            ax.set_yscale(scale[0], **scale[1])
    return finish_figure(fig, axes, "the shield and the safe actor, per training epoch", out)


def plot_who_drives(run_dirs: list[str], out: str, budget: float = BUDGET) -> str:
    """Write every eval of `run_dirs` as a point (the safe actor's share of the eval steps, the
    eval return; beside it the eval cost) to the PNG `out`, one colour per run, the last eval
    ringed; returns its path. Runs without a shield sit at share 0."""
    check_run_dirs(run_dirs)
    fig, (ax_return, ax_cost) = plt.subplots(1, 2, figsize=(11, 4))
    for index, run_dir in enumerate(run_dirs):
        evals = [r for r in read_metrics(run_dir) if r.get("eval/return") is not None]
        if not evals:
            continue
        share = [r.get("eval/safe_frac", 0.0) for r in evals]
        color = f"C{index % 10}"
        for ax, key in ((ax_return, "eval/return"), (ax_cost, "eval/cost")):
            values = [r[key] for r in evals]
            ax.scatter(share, values, s=14, color=color, label=run_label(run_dir))
            ax.scatter(share[-1:], values[-1:], s=70, facecolors="none", edgecolors=color)
    ax_cost.axhline(budget, color="k", linestyle="--", linewidth=1, label=f"budget {budget:g}")
    ax_return.set(title="eval return", xlabel="safe actor's share of the eval steps")
    ax_cost.set(title="eval cost", xlabel="safe actor's share of the eval steps")
    title = "who drives: every eval of each run (ringed: the last)"
    return finish_figure(fig, (ax_return, ax_cost), title, out, steps=False)


def draw_arena(ax, level: int, ring: dict, wall: dict) -> None:
    """A Circle task's map on `ax`: the reward ring (r = 1.5) in the `ring` line style and, from
    level 1, the walls beyond which a step costs (|x| > 1.125; at level 2 |y| too) in `wall`'s."""
    from envs import task

    theta = np.linspace(0, 2 * np.pi, 200)
    radius = task.CIRCLE_RADIUS
    ax.plot(radius * np.cos(theta), radius * np.sin(theta), **ring)
    for sign in (-1, 1) if level >= 1 else ():
        ax.axvline(sign * task.SIGWALL_LOCATE, **wall)
        if level >= 2:
            ax.axhline(sign * task.SIGWALL_LOCATE, **wall)


def finish_figure(fig, axes, title: str, out: str, steps: bool = True) -> str:
    """Grid and legend on every axis, env steps (`steps`) as 200k / 1M, the title, then save
    and close."""
    for ax in axes:
        if steps:  # an env-steps axis: 1000000 -> 1M, so that the ticks don't collide
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # a panel with no line has no legend
            ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def run_dirs_parser(description: str, out_help: str, out_required: bool = False):
    """The argument parser both run-directory CLIs share: RUN_DIR..., --out, --budget."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", required=out_required, help=out_help)
    parser.add_argument("--budget", type=float, default=BUDGET)
    return parser


def parse_run_dirs(parser: argparse.ArgumentParser, argv: list[str] | None):
    """Parsed arguments, or None after printing the error when a run directory is missing."""
    args = parser.parse_args(argv)
    try:
        check_run_dirs(args.run_dirs)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return None
    return args


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; exit status 2 on a missing run directory (argparse's SystemExit(2) for
    --diagnostics with --who-drives)."""
    parser = run_dirs_parser(
        __doc__.splitlines()[0], "PNG path (default: RUN_DIR/curves.png of the first run)"
    )
    figure = parser.add_mutually_exclusive_group()  # argparse refuses both (exit status 2)
    figure.add_argument(
        "--diagnostics",
        action="store_true",
        help="the shield's and the safe actor's curves (default out: RUN_DIR/diagnostics.png)",
    )
    figure.add_argument(
        "--who-drives",
        action="store_true",
        help="every eval's return and cost against the safe actor's share of its steps "
        "(default out: RUN_DIR/who_drives.png)",
    )
    args = parse_run_dirs(parser, argv)
    if args is None:
        return 2
    if args.who_drives:
        out = args.out or os.path.join(args.run_dirs[0], "who_drives.png")
        print(plot_who_drives(args.run_dirs, out, args.budget))
        return 0
    if args.diagnostics:
        out = args.out or os.path.join(args.run_dirs[0], "diagnostics.png")
        print(plot_diagnostics(args.run_dirs, out))
        return 0
    out = args.out or os.path.join(args.run_dirs[0], "curves.png")
    print(plot_runs(args.run_dirs, out, args.budget))
    return 0


if __name__ == "__main__":
    sys.exit(main())
