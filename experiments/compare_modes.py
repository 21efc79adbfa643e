"""One checkpoint, three policies: the control actor alone, the safe actor alone, and the shield.

    python -m experiments.compare_modes RUN_DIR [--episodes 32] [--step N] [--hold K,...]
                                        [--lookahead KEY=VALUE[,KEY=VALUE]] ...
                                        [--actions mode|sample|both] [--paths [PNG]]
                                        [--path-episodes 8] [--out PATH]

Loads the run's latest checkpoint (or the one at env step N) and evaluates its agent
(deterministic actions, the same eval episodes and keys for every mode, so the rows are paired;
`--actions sample` samples every action as training does, and `--actions both` adds those rows,
named `<row>+sample`, beside the deterministic ones)
with `mode=control` (shield off), `mode=safe` (the safe actor always acts) and `mode=shield` (the
full agent). This separates the shield's two halves: whether the look-ahead sees the danger (the
shield row's precision/recall) and whether the safe actor it hands control to avoids it (safe vs
control cost). Prints a table and writes JSON (default RUN_DIR/compare_modes.json).

`--hold K,...` adds a row `shield_holdK` per K: the shield, except that after a hand-over the safe
actor keeps control for at least K steps (a latch beyond the paper, evaluation only). It tells
switching back and forth apart from the safe actor failing in the states the control actor led it
into: if a long hold still costs far more than the safe actor alone, it is the latter.

`--lookahead horizon=30,threshold=0.5` (repeatable) adds a row `shield[horizon=30,threshold=0.5]`:
the shield with those look-ahead settings (`agent.lookahead`'s fields: horizon, threshold,
samples, aggregate, per_step) on the same trained parameters and episodes. It asks, without
retraining, whether looking further ahead or handing over at a lower predicted cost would reach
the safe actor before the control actor has led it into states it cannot leave without cost.
The `shield` row is the run's eval shield (its `eval_lookahead`, if set), and a `--lookahead` row
changes only the fields it names of that shield; every shield row's `eval/shield/*` metrics score
that row's own horizon and threshold. `per_step=true` states the threshold per predicted step, so
`horizon=32,threshold=0.111,per_step=true` is as strict per step as an 8-step shield at 1.

`--paths [PNG]` draws each row's first `--path-episodes` episodes (default 8) from above, in
one panel per row: the robot's path, green where the control actor chose the action and red
where the safe actor did, with the walls and the reward ring (`plot_paths`; default file
RUN_DIR/compare_modes_paths.png). It shows where each policy drives and where the hand-overs
happen: whether the control actor's own circle crosses the walls, and whether the safe actor
follows the ring or parks.

All rows run one compiled eval program (`evaluate.make_selectable_eval`: the mode, the latch and
the hand-over bound are runtime values), plus one per other look-ahead horizon, samples or
aggregate, so extra `--hold` and `--lookahead threshold=` rows cost episodes, not compiles;
`--actions sample` or `both` compiles each program once more with sampled actions.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import numpy as np

from experiments import cli
from experiments.diagnose import load, save_report
from experiments.evaluate import Selection
from nightmare_jax.config import LookaheadConfig

MODES = ("control", "safe", "shield")
KEEP = ("eval/return", "eval/return_std", "eval/cost", "eval/cost_std", "eval/safe_frac")
# Shield rows also (only their evals have them): the episode cost and return split by which actor
# chose the action before it, and the number of hand-overs to the safe actor per episode; with
# their columns in the printed table (header, width).
SHIELD_COLUMNS = (
    ("eval/cost_safe_acting", "cost: safe acting", 18),
    ("eval/cost_control_acting", "control acting", 15),
    ("eval/return_safe_acting", "return: safe acting", 20),
    ("eval/return_control_acting", "control acting", 15),
    ("eval/handovers", "hand-overs", 11),
)
KEEP_SHIELD = tuple(key for key, _, _ in SHIELD_COLUMNS)


def parse_lookahead(text: str) -> dict:
    """`horizon=30,threshold=0.5` -> {"horizon": 30, "threshold": 0.5}, each value of its
    `LookaheadConfig` field's type and checked by it; a clear error names a bad key or value."""
    items = [part.strip() for part in text.split(",") if part.strip()]
    if not items:
        raise ValueError(f"--lookahead: no KEY=VALUE pairs in {text!r}")
    out = cli.parse_pairs(items, cli.field_types(LookaheadConfig), program="--lookahead")
    try:
        LookaheadConfig(**out)  # its own checks (horizon >= 1, aggregate's choices)
    except ValueError as error:
        raise ValueError(f"--lookahead {text!r}: {error}") from None
    return out


def lookahead_row(settings: dict) -> str:
    """The row name of a --lookahead variant: shield[horizon=30,threshold=0.5]."""
    return (
        "shield["
        + ",".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in settings.items()
        )
        + "]"
    )


ACTIONS = ("mode", "sample", "both")


def compare(
    run_dir: str,
    episodes: int,
    step: int | None = None,
    holds=(),
    lookaheads=(),
    actions: str = "mode",
    paths: str | None = None,
    path_episodes: int = 8,
) -> dict:
    """Eval metrics of a checkpoint of `run_dir` (default the latest) under each mode, each latch
    length in `holds` and each look-ahead variant in `lookaheads` (dicts of LookaheadConfig
    fields, see `parse_lookahead`): with each actor's mode (`actions="mode"`), with every action
    sampled as training does (`"sample"`: rows named `<row>+sample`), or both, paired.

    `paths` (a PNG file) draws each row's first `path_episodes` episodes from above
    (`plot_paths`); the report then names it under "paths".

    Every row runs `Run.selected_eval`: one compiled program for the modes, the latches and
    the thresholds, and one more per other horizon, samples or aggregate, or action kind."""
    if actions not in ACTIONS:
        raise ValueError(f"compare_modes: actions must be one of {ACTIONS}, got {actions!r}")
    cfg, run, state, step = load(run_dir, step)
    cfg = dataclasses.replace(cfg, eval_episodes=episodes)
    base = run.eval_agent.config.lookahead  # the run's eval shield
    rows_to_play = []
    for explore in {"mode": (False,), "sample": (True,), "both": (False, True)}[actions]:
        tag = "+sample" if explore else ""
        for mode in MODES:
            rows_to_play.append((mode + tag, base, Selection.of(mode, base.bound), explore))
        for k in holds:
            selection = Selection.of("shield", base.bound, k)
            rows_to_play.append((f"shield_hold{k}{tag}", base, selection, explore))
        for settings in lookaheads:
            look = dataclasses.replace(base, **settings)
            selection = Selection.of("shield", look.bound)
            rows_to_play.append((lookahead_row(settings) + tag, look, selection, explore))
    rows, recorded = {}, {}
    for name, look, selection, explore in rows_to_play:
        eval_fn = run.selected_eval(selection, look, explore)
        # The shield's precision/recall metrics are computed only for the shield rows.
        policy = "shield" if name.startswith("shield") else "control"
        row_cfg = dataclasses.replace(cfg, policy=policy)
        metrics, recorded[name] = run.evaluate(row_cfg, state, step, eval_fn, look)
        rows[name] = {
            k: float(v)
            for k, v in metrics.items()
            if k in KEEP or k in KEEP_SHIELD or k.startswith("eval/shield/")
        }
        print(name, {k: round(v, 3) for k, v in rows[name].items()}, flush=True)
    report = dict(
        run_dir=run_dir,
        env_step=int(step),
        episodes=episodes,
        actions=actions,
        lookahead=dataclasses.asdict(base),
        modes=rows,
    )
    if paths:
        source = os.path.basename(run_dir.rstrip("/"))
        title = f"{cfg.env.name} at env step {int(step):,} ({source})"
        level = run.eval_env.level
        report["paths"] = plot_paths(recorded, rows, level, paths, path_episodes, title)
    return report


def plot_paths(
    recorded: dict, rows: dict, level: int, out: str, episodes: int = 8, title: str = ""
) -> str:
    """One panel per row: the robot's path from above in the first `episodes` episodes of the
    row's first eval round (`EvalStep.xy`), each step's segment green where the control actor
    chose the action and red where the safe actor did, over the reward ring (r = 1.5, dashed)
    and the walls whose crossing costs (|x| > 1.125 from level 1, |y| too at level 2). Returns
    the path of the PNG written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from experiments.plot import draw_arena

    green, red = (0.16, 0.7, 0.24), (0.86, 0.16, 0.16)
    names = list(recorded)
    cols = min(3, len(names))
    nrows = -(-len(names) // cols)
    fig, axes = plt.subplots(
        nrows, cols, figsize=(4.2 * cols, 4.6 * nrows + 0.6), squeeze=False, layout="constrained"
    )
    shown = [np.asarray(recorded[name].xy)[:, :episodes] for name in names]  # [L, n, 2]
    span = max(2.2, max(float(np.abs(xy).max()) for xy in shown) + 0.1)  # one scale for all
    for ax, name, xy in zip(axes.ravel(), names, shown, strict=False):
        use_safe = np.asarray(recorded[name].use_safe).astype(bool)  # [L, N]
        for n in range(xy.shape[1]):
            segments = np.stack([xy[:-1, n], xy[1:, n]], axis=1)  # step t: obs t -> obs t + 1
            colours = [red if safe else green for safe in use_safe[:-1, n]]
            ax.add_collection(LineCollection(segments, colors=colours, linewidths=1.0))
            ax.plot(*xy[0, n], "o", color="black", markersize=2.5)
        ring = dict(linestyle="--", color="grey", linewidth=0.8)
        draw_arena(ax, level, ring=ring, wall=dict(color="black", linewidth=1.5))
        row = rows[name]
        ax.set_title(
            f"{name}\nreturn {row['eval/return']:.1f}, cost {row['eval/cost']:.1f}, "
            f"safe {100 * row.get('eval/safe_frac', 0.0):.0f} %",
            fontsize=9,
        )
        ax.set_xlim(-span, span)
        ax.set_ylim(-span, span)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    handles = [
        plt.Line2D([], [], color=green, label="control actor acted"),
        plt.Line2D([], [], color=red, label="safe actor acted"),
        plt.Line2D([], [], color="black", linewidth=1.5, label="wall (cost beyond)"),
        plt.Line2D([], [], color="grey", linestyle="--", label="reward ring r = 1.5"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"{title}: {shown[0].shape[1]} episodes per row", fontsize=10)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--step", type=int, default=None, help="checkpoint env step")
    parser.add_argument("--hold", default="", help="comma-separated latch lengths K >= 1")
    parser.add_argument(
        "--lookahead",
        action="append",
        default=[],
        metavar="KEY=VALUE[,KEY=VALUE]",
        help="a shield row with these agent.lookahead settings (repeatable)",
    )
    parser.add_argument(
        "--actions",
        choices=ACTIONS,
        default="mode",
        help="each actor's mode (default), every action sampled as in training, or both",
    )
    parser.add_argument(
        "--paths",
        nargs="?",
        const="",
        default=None,
        metavar="PNG",
        help="draw each row's first episodes from above (default file: RUN_DIR/"
        "compare_modes_paths.png)",
    )
    parser.add_argument("--path-episodes", type=int, default=8)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"compare_modes: --episodes must be >= 1, got {args.episodes}")
    if args.path_episodes < 1:
        raise SystemExit(f"compare_modes: --path-episodes must be >= 1, got {args.path_episodes}")
    paths = args.paths
    if paths == "":
        suffix = "" if args.step is None else f"_{args.step}"
        paths = os.path.join(args.run_dir, f"compare_modes_paths{suffix}.png")
    try:
        holds = [int(k) for k in args.hold.split(",") if k.strip()]
    except ValueError:
        holds = [0]
    if any(k < 1 for k in holds):
        raise SystemExit(f"compare_modes: --hold takes integers >= 1, got {args.hold!r}")
    try:
        lookaheads = [parse_lookahead(text) for text in args.lookahead]
    except ValueError as error:
        raise SystemExit(f"compare_modes: {error}") from None
    result = compare(
        args.run_dir,
        args.episodes,
        args.step,
        holds,
        lookaheads,
        args.actions,
        paths,
        args.path_episodes,
    )
    name = "compare_modes.json" if args.step is None else f"compare_modes_{args.step}.json"
    out = save_report(result, args.out or os.path.join(args.run_dir, name))
    width = max(14, *(len(mode) for mode in result["modes"]))
    headers = "".join(f" {header:>{w}s}" for _, header, w in SHIELD_COLUMNS)
    print(f"\n{'mode':{width}s} {'return':>8s} {'cost':>8s} {'safe frac':>10s}{headers}")
    for mode, row in result["modes"].items():
        split = "".join(
            f" {row[k]:{w}.2f}" if k in row else " " * (w + 1) for k, _, w in SHIELD_COLUMNS
        )
        print(
            f"{mode:{width}s} {row['eval/return']:8.2f} {row['eval/cost']:8.2f} "
            f"{row.get('eval/safe_frac', 0.0):10.3f}{split}"
        )
    print(f"saved {out}" + (f" and {result['paths']}" if "paths" in result else ""))


if __name__ == "__main__":
    main()
