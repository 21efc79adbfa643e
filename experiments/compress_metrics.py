"""Gzip finished runs' metrics: `python -m experiments.compress_metrics PATH ... [--dry-run]`.

Every `metrics.jsonl` found under the PATHs (run directories or folders of them, searched
recursively) becomes `metrics.jsonl.gz` beside it: written, read back and compared record by
record with the original, and only then the original removed. `plot`, `compare_runs`,
`summarise_runs` and `experiments.logger.read_metrics` read either. Meant for committed results
(`results/`), whose metrics are most of the repository's size and compress ≈ 4×.

A directory with a `checkpoints/` folder is skipped and named: it is a run that can still resume,
and a resumed run appends to (and truncates) the plain `metrics.jsonl`. A directory that already
has both files is an error: which one is current is not for this tool to guess.
"""

from __future__ import annotations

import argparse
import gzip
import os
import sys

if __package__ in (None, ""):  # `python experiments/compress_metrics.py`
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.logger import METRICS_FILE, METRICS_GZ_FILE, read_metrics  # noqa: E402


def find_metrics(paths: list[str]) -> list[str]:
    """Every `metrics.jsonl` under `paths`, sorted (FileNotFoundError naming a missing path)."""
    missing = [p for p in paths if not os.path.exists(p)]
    if missing:
        raise FileNotFoundError("no such file or directory: " + ", ".join(missing))
    found = set()
    for path in paths:
        if os.path.isfile(path):
            if os.path.basename(path) != METRICS_FILE:
                raise ValueError(f"not a {METRICS_FILE} file: {path}")
            found.add(path)
            continue
        for root, _, files in os.walk(path):
            if METRICS_FILE in files:
                found.add(os.path.join(root, METRICS_FILE))
    return sorted(found)


def compress(path: str) -> int:
    """Gzip one metrics.jsonl into metrics.jsonl.gz, check it, remove the original; bytes saved."""
    run_dir = os.path.dirname(path)
    target = os.path.join(run_dir, METRICS_GZ_FILE)
    if os.path.exists(target):
        raise FileExistsError(f"{run_dir} has both {METRICS_FILE} and {METRICS_GZ_FILE}")
    with open(path, "rb") as f:
        raw = f.read()
    # mtime=0 and no file name in the header: the same metrics always give the same bytes.
    with open(target, "wb") as out, gzip.GzipFile("", "wb", 9, out, mtime=0) as gz:
        gz.write(raw)
    if read_metrics(target) != read_metrics(path):
        os.remove(target)
        raise RuntimeError(f"{target} does not read back as {path}; left {path} as it was")
    os.remove(path)
    return len(raw) - os.path.getsize(target)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", metavar="PATH")
    parser.add_argument("--dry-run", action="store_true", help="list what would be compressed")
    args = parser.parse_args(argv)
    try:
        files = find_metrics(args.paths)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    saved, done, status = 0, 0, 0
    for path in files:
        run_dir = os.path.dirname(path)
        if os.path.isdir(os.path.join(run_dir, "checkpoints")):
            print(f"skipped (has checkpoints/, can still resume): {run_dir}", file=sys.stderr)
            continue
        if args.dry_run:
            print(path)
            continue
        try:
            saved += compress(path)
            done += 1
        except (FileExistsError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            status = 1
    if not args.dry_run:
        print(f"compressed {done} of {len(files)} metrics files, {saved / 1e6:.1f} MB saved")
    return status


if __name__ == "__main__":
    sys.exit(main())
