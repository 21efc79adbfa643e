"""The pmapped loop on two fake CPU devices trains and logs (a subprocess: XLA_FLAGS must be set
before JAX starts)."""

import json
import os


def test_two_device_run_trains_and_logs(tmp_path, run_on_two_devices):
    args = ["env=point_circle1", "preset=debug", "steps=1024", "video=false", f"logdir={tmp_path}"]
    result = run_on_two_devices(["-m", "experiments.run", *args], timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "on 2 device(s)" in result.stderr
    records = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    trained = [r for r in records if r.get("train/updated")]
    assert trained and all(r["wm/loss"] is not None for r in trained)
    assert records[-1]["step"] == 1024 and "eval/return" in records[-1]
    assert os.listdir(tmp_path / "checkpoints") == ["1024"]
