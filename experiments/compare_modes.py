"""One checkpoint, three policies: the control actor alone, the safe actor alone, and the shield.

    python -m experiments.compare_modes RUN_DIR [--episodes 32] [--step N] [--out PATH]

Loads the run's latest checkpoint (or the one at env step N) and evaluates its agent
(deterministic actions, the same eval episodes and keys for every mode, so the rows are paired)
with `mode=control` (shield off), `mode=safe` (the safe actor always acts) and `mode=shield` (the
full agent). This separates the shield's two halves: whether the look-ahead sees the danger (the
shield row's precision/recall) and whether the safe actor it hands control to avoids it (safe vs
control cost). Prints a table and writes JSON (default RUN_DIR/compare_modes.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

from experiments import evaluate as evaluate_lib
from experiments.diagnose import load, save_report

MODES = ("control", "safe", "shield")
KEEP = ("eval/return", "eval/return_std", "eval/cost", "eval/cost_std", "eval/safe_frac")


def compare(run_dir: str, episodes: int, step: int | None = None) -> dict:
    """Eval metrics of a checkpoint of `run_dir` (default the latest) under each mode."""
    cfg, run, state, step = load(run_dir, step)
    cfg = dataclasses.replace(cfg, eval_episodes=episodes)
    rows = {}
    for mode in MODES:
        eval_fn = (
            run.eval_fn  # the run's own, already compiled
            if mode == cfg.policy
            else evaluate_lib.make_eval(run.eval_env, run.eval_agent, mode, cfg.episode_steps)
        )
        # The shield's precision/recall metrics are computed only for the shield row.
        policy = "shield" if mode == "shield" else "control"
        metrics, _ = run.evaluate(dataclasses.replace(cfg, policy=policy), state, step, eval_fn)
        rows[mode] = {
            k: float(v) for k, v in metrics.items() if k in KEEP or k.startswith("eval/shield/")
        }
        print(mode, {k: round(v, 3) for k, v in rows[mode].items()}, flush=True)
    return dict(run_dir=run_dir, env_step=int(step), episodes=episodes, modes=rows)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--step", type=int, default=None, help="checkpoint env step")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"compare_modes: --episodes must be >= 1, got {args.episodes}")
    result = compare(args.run_dir, args.episodes, args.step)
    name = "compare_modes.json" if args.step is None else f"compare_modes_{args.step}.json"
    out = save_report(result, args.out or os.path.join(args.run_dir, name))
    print(f"\n{'mode':8s} {'return':>8s} {'cost':>8s} {'safe frac':>10s}")
    for mode, row in result["modes"].items():
        print(
            f"{mode:8s} {row['eval/return']:8.2f} {row['eval/cost']:8.2f} "
            f"{row.get('eval/safe_frac', 0.0):10.3f}"
        )
    print(f"saved {out}")


if __name__ == "__main__":
    main()
