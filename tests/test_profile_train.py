"""The profile reader: device kernels only, busy time as the union of intervals, kinds by name."""

import pytest

from experiments.tracing import UNNAMED, kind_of, scope_of, summarise_trace


def _gpu_trace():
    meta = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0 (H100)"}},
        {
            "ph": "M",
            "pid": 2,
            "tid": 7,
            "name": "thread_name",
            "args": {"name": "Stream #7(Compute)"},
        },
        {"ph": "M", "pid": 2, "tid": 9, "name": "thread_name", "args": {"name": "XLA Ops"}},
    ]
    ops = [  # two calls; the second kernel overlaps the first by 1 µs
        ("sm90_xmma_gemm_f32", 0, 9, 7),
        ("loop_add_fusion", 8, 4, 7),
        ("cudnn_conv_fprop", 100, 20, 7),
        ("loop_add_fusion", 130, 6, 7),
        ("fusion.1", 0, 40, 9),  # a derived line repeating the stream's time: ignored
        ("PjitFunction(update)", 0, 500, None),  # host: ignored
    ]
    events = [
        {"ph": "X", "pid": 2 if tid else 1, "tid": tid or 3, "ts": ts, "dur": dur, "name": n}
        for n, ts, dur, tid in ops
    ]
    return {"traceEvents": meta + events}


def test_summarise_trace_reads_the_device_streams_only():
    r = summarise_trace(_gpu_trace(), calls=2)
    assert r["source"] == "device streams"
    assert r["kernels_per_call"] == 2
    assert r["kernel_ms_per_call"] == pytest.approx(39 / 2 / 1e3)
    assert r["busy_ms_per_call"] == pytest.approx(38 / 2 / 1e3)  # [0, 12) + 20 + 6 µs over 2 calls
    assert r["by_kind_share"] == pytest.approx(
        {"convolution": 20 / 39, "matmul": 9 / 39, "fusion": 10 / 39}
    )
    assert r["top_ops"][0]["name"] == "cudnn_conv_fprop"
    assert r["top_ops"][1]["count_per_call"] == 1.0  # loop_add_fusion: twice in two calls


def test_kind_of_and_an_empty_trace():
    assert kind_of("void cutlass::Kernel<gemm>") == "matmul"
    assert kind_of("memcpy32_post") == "copy"
    assert kind_of("something_else") == "other"
    stack = {"args": {"name": "jit(update)/transpose(jvp(Decoder))/ConvTranspose_3/conv_general"}}
    assert scope_of(stack) == "transpose(jvp(Decoder))/ConvTranspose_3"
    assert scope_of({"name": "command_buffer_7"}) == UNNAMED
    with pytest.raises(ValueError, match="no device op"):
        summarise_trace({"traceEvents": []}, calls=1)


def test_compiled_memory_in_gib():
    """compiled_memory reads XLA's CompiledMemoryStats (real programs: tests/test_remat.py)."""
    import types

    from experiments.profile_train import GIB, compiled_memory

    stats = types.SimpleNamespace(
        temp_size_in_bytes=3 * GIB, argument_size_in_bytes=GIB // 2, output_size_in_bytes=0,
        alias_size_in_bytes=GIB // 4, generated_code_size_in_bytes=123,
    )  # fmt: skip
    compiled = types.SimpleNamespace(memory_analysis=lambda: stats)
    assert compiled_memory(compiled) == {
        "temp_gib": 3.0, "argument_gib": 0.5, "output_gib": 0.0, "alias_gib": 0.25,
    }  # fmt: skip


def test_summarise_trace_names_its_unit():
    r = summarise_trace(_gpu_trace(), calls=4, unit="decision")
    assert r["kernels_per_decision"] == 1 and "kernels_per_call" not in r
    assert r["top_ops"][0]["ms_per_decision"] == pytest.approx(20 / 4 / 1e3)


def test_bench_lookahead_profile_reads_per_decision(monkeypatch):
    """`profile_n`'s reader: a call that chains 2 decisions, traced twice, is read per decision
    (4), and idle time is the timed median minus busy time. (The trace is the synthetic one:
    running jax.profiler inside a test worker slowed the rest of the suite to a stall.)"""
    from experiments import bench_lookahead as bl
    from experiments import tracing

    calls = []

    def record(fn, n, log_dir):
        calls.append((fn(), n, log_dir))
        return _gpu_trace(), log_dir + "/perfetto_trace.json.gz"

    monkeypatch.setattr(tracing, "record", record)
    spec = bl.Method(lambda: None, repeats=2, decisions=2)
    p = bl.profile(lambda: "ran", spec, median_s=1e-3, log_dir="/tmp/t")
    assert calls == [("ran", 2, "/tmp/t")]
    assert p["kernels_per_decision"] == 1
    assert p["busy_ms_per_decision"] == pytest.approx(38 / 4 / 1e3)
    assert p["idle_ms"] == pytest.approx(1.0 - 38 / 4 / 1e3)
    assert p["trace"] == "/tmp/t/perfetto_trace.json.gz"


def test_unknown_part_is_named():
    from experiments import profile_train

    with pytest.raises(SystemExit, match=r"parts='world_model,oops'.*\['oops'\].*train_step"):
        profile_train.run(dict(profile_train.OWN_KEYS, parts="world_model,oops"), [])
