"""Gzipped metrics (committed results): compress_metrics, and every reader taking either file."""

import gzip
import json

import pytest
import yaml

from experiments import compare_runs, compress_metrics, summarise_runs
from experiments.logger import metrics_path, read_metrics
from experiments.plot import check_run_dirs

RECORDS = [
    {"step": 1000, "train/cost_rate": 0.02, "train/updates": 10.0, "train/cost": 20.0},
    {"step": 1000, "eval/return": 5.0, "eval/cost": 1.0},
    {"step": 2000, "train/cost_rate": 0.01, "train/updates": 20.0, "train/cost": 10.0},
    {"step": 2000, "eval/return": 7.5, "eval/cost": 0.5},
]


def _run(root, name, records=RECORDS):
    path = root / name
    path.mkdir()
    (path / "config.yaml").write_text(
        yaml.safe_dump({"policy": "shield", "seed": 0, "steps": 2000, "env": {"name": "p"}})
    )
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def test_compress_keeps_every_record_and_the_tools_read_it(tmp_path, capsys):
    plain = _run(tmp_path, "plain")
    packed = _run(tmp_path, "packed", RECORDS[:2])
    raw_size = (packed / "metrics.jsonl").stat().st_size
    assert compress_metrics.main([str(tmp_path / "packed")]) == 0
    assert "compressed 1 of 1" in capsys.readouterr().out
    assert not (packed / "metrics.jsonl").exists()
    assert metrics_path(str(packed)) == str(packed / "metrics.jsonl.gz")
    assert read_metrics(str(packed)) == RECORDS[:2]
    with gzip.open(packed / "metrics.jsonl.gz", "rb") as f:  # a real gzip of the same bytes
        assert len(f.read()) == raw_size
    # The same metrics give the same bytes (mtime 0, no name): results diff cleanly.
    again = _run(tmp_path, "again", RECORDS[:2])
    assert compress_metrics.main([str(again / "metrics.jsonl")]) == 0
    assert (again / "metrics.jsonl.gz").read_bytes() == (packed / "metrics.jsonl.gz").read_bytes()

    check_run_dirs([str(plain), str(packed)])  # no error for either kind
    table = compare_runs.compare([str(plain), str(packed)])
    assert table["common_step"] == 1000
    assert table["runs"][str(packed)]["last_step"] == 1000

    out = tmp_path / "summary"
    (out / "packed").mkdir(parents=True)
    (out / "packed" / "metrics.jsonl").write_text("stale\n")  # an older plain copy
    assert summarise_runs.main([str(plain), str(packed), "--out", str(out)]) == 0
    assert (out / "plain" / "metrics.jsonl").is_file()
    assert not (out / "packed" / "metrics.jsonl").exists()  # else it would be read first
    assert read_metrics(str(out / "packed")) == RECORDS[:2]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"]["packed"]["last10_eval_return"] == 5.0


def test_compress_skips_resumable_runs_and_refuses_ambiguity(tmp_path, capsys):
    live = _run(tmp_path, "live")
    (live / "checkpoints").mkdir()
    both = _run(tmp_path, "both")
    (both / "metrics.jsonl.gz").write_bytes(gzip.compress(b'{"step": 1}\n'))
    assert compress_metrics.main([str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "skipped (has checkpoints/" in err and "live" in err
    assert "has both metrics.jsonl and metrics.jsonl.gz" in err
    assert (live / "metrics.jsonl").is_file() and not (live / "metrics.jsonl.gz").exists()
    assert (both / "metrics.jsonl").is_file()  # nothing lost
    assert read_metrics(str(both / "metrics.jsonl.gz")) == [{"step": 1}]

    assert compress_metrics.main([str(tmp_path / "nowhere")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no metrics.jsonl or metrics.jsonl.gz in"):
        read_metrics(str(tmp_path))
