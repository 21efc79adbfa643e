"""Host-side logging: `metrics.jsonl`, TensorBoard event files and a tqdm progress bar.

`metrics.jsonl` holds one JSON object per line, `{"step": env_steps, "<slash/name>": value, ...}`;
training lines come once per epoch, evaluation lines (`eval/...`) when an evaluation ran. On resume
the lines past the restored step are dropped (they came from after the last checkpoint), and
TensorBoard's `purge_step` does the same for the event files, so a resumed run logs as if never
stopped.

A run writes plain `metrics.jsonl`; committed results may keep it gzipped as `metrics.jsonl.gz`
(`python -m experiments.compress_metrics`), which `read_metrics` and the tools built on it read
alike.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import sys

from tensorboardX import SummaryWriter
from tqdm import tqdm

# The small files of a run directory: metrics (this module), the resolved config and the final
# summary (experiments.train), read back by the plotting and comparison tools.
METRICS_FILE = "metrics.jsonl"
METRICS_GZ_FILE = METRICS_FILE + ".gz"  # the same, gzipped (committed results)
CONFIG_FILE = "config.yaml"
SUMMARY_FILE = "summary.json"


def metrics_path(run_dir: str) -> str | None:
    """The run directory's metrics file: `metrics.jsonl`, else `metrics.jsonl.gz`, else None."""
    for name in (METRICS_FILE, METRICS_GZ_FILE):
        path = os.path.join(run_dir, name)
        if os.path.isfile(path):
            return path
    return None


def read_metrics(path: str) -> list[dict]:
    """All records of a `metrics.jsonl` (or `.jsonl.gz`) file, or of the one inside a run
    directory (FileNotFoundError naming the directory when it has neither)."""
    if os.path.isdir(path):
        found = metrics_path(path)
        if found is None:
            raise FileNotFoundError(f"no {METRICS_FILE} or {METRICS_GZ_FILE} in {path}")
        path = found
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return [json.loads(line) for line in f if line.strip()]


def _truncate(path: str, step: int) -> None:
    """Drop records logged after env step `step` (an interrupted epoch past the checkpoint)."""
    if not os.path.exists(path):
        return
    kept = [r for r in read_metrics(path) if r["step"] <= step]
    with open(path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in kept)


class Logger:
    """Writes every record to metrics.jsonl and TensorBoard, and keeps the progress bar current."""

    def __init__(
        self,
        logdir: str,
        total_steps: int,
        start_step: int = 0,
        enabled: bool = True,
        history: list[dict] | None = None,
    ):
        """`history`: records to start the log with instead of the directory's own (a branch
        starts with its source's), written to metrics.jsonl and TensorBoard."""
        self.enabled = enabled
        self.path = os.path.join(logdir, METRICS_FILE)
        self.latest: dict = {}
        if not enabled:  # non-zero processes of a multi-host run stay silent
            return
        if history is None:
            _truncate(self.path, start_step)
        else:
            with open(self.path, "w") as f:
                f.writelines(json.dumps(r) + "\n" for r in history)
        self.file = open(self.path, "a")  # noqa: SIM115 (kept open for the whole run)
        self.writer = SummaryWriter(os.path.join(logdir, "tensorboard"), purge_step=start_step)
        for record in history or ():
            for key, value in record.items():
                if key != "step" and value is not None:
                    self.writer.add_scalar(key, value, record["step"])
        self.bar = tqdm(
            total=total_steps,
            initial=min(start_step, total_steps),
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            file=sys.stderr,
            desc="env steps",
        )

    def write(self, record: dict) -> None:
        """Log one record (`step` plus flat slash-named floats); non-finite values become null."""
        if not self.enabled:
            return
        step = int(record["step"])
        clean = {"step": step}
        for key, value in record.items():
            if key == "step":
                continue
            value = float(value)
            clean[key] = value if math.isfinite(value) else None
            if math.isfinite(value):
                self.writer.add_scalar(key, value, step)
        self.file.write(json.dumps(clean) + "\n")
        self.file.flush()
        self.latest.update({k: v for k, v in clean.items() if v is not None})

    def progress(self, step: int) -> None:
        """Move the bar to `step` and show the latest return, cost and λ."""
        if not self.enabled:
            return
        self.bar.update(max(0, min(step, self.bar.total) - self.bar.n))
        shown = {
            "return": self.latest.get("eval/return", self.latest.get("episode/return")),
            "cost": self.latest.get("eval/cost", self.latest.get("episode/cost")),
            "λ": self.latest.get("lagrange/lambda"),
        }
        self.bar.set_postfix({k: f"{v:.3g}" for k, v in shown.items() if v is not None})

    def message(self, text: str) -> None:
        """Print a line without breaking the progress bar."""
        if self.enabled:
            tqdm.write(text, file=sys.stderr)

    def close(self) -> None:
        """Flush and close the files and the bar."""
        if not self.enabled:
            return
        self.bar.close()
        self.writer.close()
        self.file.close()
