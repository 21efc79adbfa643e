"""Reading a jax.profiler trace: the device's kernels, busy time, kinds, model scopes, top ops.

Shared by `experiments.profile_train` (the two updates) and `experiments.bench_lookahead`
(`profile_n`: one shield decision). `record(fn, calls, log_dir)` runs fn under the profiler and
returns its Perfetto trace; `summarise_trace(trace, calls)` reads it: the device's busy time per
call (the union of its kernels' intervals), kernels per call, and the time by kind, by JAX name
scope and by op; `profile` does both and adds the idle time against a timed wall clock.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re

import jax
import numpy as np

# Kind of a device op, from its kernel / HLO name (first match wins).
KINDS = (
    ("convolution", re.compile(r"conv|cudnn|implicit_gemm|wgrad|dgrad|fprop", re.I)),
    ("matmul", re.compile(r"gemm|dot|cublas|matmul|sm\d+_xmma|cutlass", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy|transpose", re.I)),
    ("reduce_sort", re.compile(r"reduce|sort|scan|argmax|cub::", re.I)),
    ("collective", re.compile(r"nccl|all-reduce|all_reduce|allreduce|all-gather", re.I)),
    ("fusion", re.compile(r"fusion|loop_|input_|elementwise|kernel", re.I)),
)


def kind_of(name: str) -> str:
    """The kind of a device op by its name (see KINDS); 'other' if none matches."""
    for kind, pattern in KINDS:
        if pattern.search(name):
            return kind
    return "other"


def _busy(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals."""
    total, end = 0.0, -np.inf
    for s, e in sorted(intervals):
        if e <= end:
            continue
        total += e - max(s, end)
        end = e
    return total


def device_events(trace: dict) -> tuple[list[dict], str]:
    """The trace's op events on the accelerator ('X' events of a process named like a GPU/TPU
    device); on a CPU backend, those of XLA's CPU threads. Returns (events, where)."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") != "M":
            continue
        if e.get("name") == "process_name":
            procs[e["pid"]] = e["args"]["name"]
        elif e.get("name") == "thread_name":
            threads[(e["pid"], e.get("tid"))] = e["args"]["name"]
    ops = [e for e in events if e.get("ph") == "X" and "dur" in e]
    device_pids = {p for p, n in procs.items() if re.search(r"/device:(GPU|TPU)", n)}
    if device_pids:
        ops = [e for e in ops if e["pid"] in device_pids]
        # A GPU device carries its kernels on "Stream #k" lines beside derived lines ("XLA Ops",
        # "XLA Modules", ...) that repeat the same time: keep the streams where there are any.
        streams = {k for k, n in threads.items() if k[0] in device_pids and n.startswith("Stream")}
        if streams:
            return [e for e in ops if (e["pid"], e.get("tid")) in streams], "device streams"
        return ops, "device"
    cpu = {k for k, n in threads.items() if re.search(r"XLAEigen|XLACpu|tf_XLA", n)}
    ops = [e for e in ops if (e["pid"], e.get("tid")) in cpu]
    # The CPU runtime's wrappers span the ops they run: not ops themselves.
    return [e for e in ops if not e["name"].startswith("ThunkExecutor")], "cpu threads"


UNNAMED = "(no name stack: loop bodies run as command buffers, i.e. the scans)"


def scope_of(event: dict) -> str:
    """Where in the model an op comes from: the first two parts of its JAX name stack
    (e.g. "transpose(jvp(Decoder))/ConvTranspose_3", the decoder's last layer's backward pass)."""
    name = event.get("args", {}).get("name")
    if not name:
        return UNNAMED
    return "/".join(re.sub(r"^jit\([^)]*\)/", "", name).split("/")[:2])


def summarise_trace(trace: dict, calls: int, top: int = 15, unit: str = "call") -> dict:
    """Device busy time, kernel count, time by kind, by model scope, and the top ops of one
    trace of `calls` calls, per call (keys `..._per_{unit}`: `unit` names what a call is)."""
    ops, where = device_events(trace)
    if not ops:
        raise ValueError("the trace holds no device op events")
    by_name = collections.defaultdict(lambda: [0.0, 0])
    by_kind = collections.defaultdict(float)
    by_scope = collections.defaultdict(float)
    for e in ops:
        by_scope[scope_of(e)] += e["dur"]
        name = e.get("args", {}).get("hlo_op") or e["name"]
        by_name[name][0] += e["dur"]
        by_name[name][1] += 1
        by_kind[kind_of(e["name"] + " " + name)] += e["dur"]
    total = sum(e["dur"] for e in ops)
    busy = _busy([(e["ts"], e["ts"] + e["dur"]) for e in ops])
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][0])[:top]
    per = f"_per_{unit}"
    return {
        "source": where,
        "busy_ms" + per: busy / calls / 1e3,
        "kernel_ms" + per: total / calls / 1e3,
        "kernels" + per: len(ops) / calls,
        "by_kind_share": {k: v / total for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])},
        "by_scope_ms" + per: {
            k: v / calls / 1e3 for k, v in sorted(by_scope.items(), key=lambda kv: -kv[1])[:top]
        },
        "top_ops": [
            {"name": n, "ms" + per: d / calls / 1e3, "count" + per: c / calls, "share": d / total}
            for n, (d, c) in ranked
        ],
    }


def record(fn, calls: int, log_dir: str) -> tuple[dict, str]:
    """Run fn `calls` times under the profiler; its Perfetto trace, parsed, and the path."""
    before = set(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        for _ in range(calls):
            jax.block_until_ready(fn())
    found = set(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    new = sorted(found - before, key=os.path.getmtime)
    if not new:
        raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {log_dir}")
    with gzip.open(new[-1]) as f:
        return json.load(f), new[-1]


def profile(
    fn, calls: int, log_dir: str, wall_ms: float, per: int | None = None, unit: str = "call"
) -> dict:
    """`calls` calls of fn recorded and summarised per `unit` (`per` units in all; default one
    per call), plus `idle_ms`, the timed `wall_ms` per unit minus the busy time (the device
    waiting on the host's dispatch and between kernels), and `trace`, the raw trace's path."""
    trace, path = record(fn, calls, log_dir)
    summary = summarise_trace(trace, calls if per is None else per, unit=unit)
    summary["idle_ms"] = max(0.0, wall_ms - summary[f"busy_ms_per_{unit}"])
    summary["trace"] = path
    return summary
