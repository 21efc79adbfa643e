"""Profile: where one world-model update and one behaviour update spend their device time.

    python -m experiments.profile_train [env=point_circle1] [preset=default] [repeats=3]
                                        [out=PATH] [trace_dir=DIR] [trace=true] [memory_only=false]
                                        [any experiments.run override,
                                        e.g. agent.batch_size=64 agent.compute_dtype=bfloat16]

Builds the run's agent (same config as `python -m experiments.run`, one device, no collectives),
times each update on a synthetic batch of the run's shapes (update times do not depend on the
pixel values), then records `repeats` calls of each under `jax.profiler.trace` and reads the
Perfetto trace it writes: the device's busy time per call (the union of its kernels' intervals),
kernels launched per call, and the ops that take the time, by name and by kind (convolution,
matmul, fused elementwise, copies, reductions/sorts, collectives). Wall time minus busy time is
the device idling between kernels: launch latency and host work. (No FLOP count: XLA's cost
analysis counts a while loop's body once, whatever its trip count, so for these scan-heavy
programs it would undercount.)
Each update's compiled memory (XLA's buffer assignment: scratch, arguments, outputs) is recorded
too; `memory_only=true` compiles both updates and reports only that, without running them, so it
works for shapes the machine could not run (e.g. the default preset's memory on a small CPU);
`trace=false` times the updates and reports their memory without the profiler.
Prints a table and writes JSON (default benchmarks/results/profile_train_<backend>.json); the raw
traces stay under trace_dir (default /tmp/profile_train) for https://ui.perfetto.dev.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import sys
import time

import jax
import numpy as np

from experiments import bench_train
from experiments import config as config_lib
from experiments.bench_lookahead import timed
from nightmare_jax import Agent
from nightmare_jax.testing import synthetic_batch

OWN_KEYS = {
    "repeats": 3,
    "out": None,
    "trace_dir": "/tmp/profile_train",
    "memory_only": False,
    "trace": True,
}
GIB = 2**30

# Kind of a device op, from its kernel / HLO name (first match wins).
KINDS = (
    ("convolution", re.compile(r"conv|cudnn|implicit_gemm|wgrad|dgrad|fprop", re.I)),
    ("matmul", re.compile(r"gemm|dot|cublas|matmul|sm\d+_xmma|cutlass", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy|transpose", re.I)),
    ("reduce_sort", re.compile(r"reduce|sort|scan|argmax|cub::", re.I)),
    ("collective", re.compile(r"nccl|all-reduce|all_reduce|allreduce|all-gather", re.I)),
    ("fusion", re.compile(r"fusion|loop_|input_|elementwise|kernel", re.I)),
)


def parse(argv: list[str]) -> tuple[dict, list[str]]:
    """Split this program's keys (repeats, out, trace_dir) from the run overrides."""
    return bench_train.parse(argv, OWN_KEYS, program="profile_train")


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


def summarise_trace(trace: dict, calls: int, top: int = 15) -> dict:
    """Per-call device busy time, kernel count, time by kind, by model scope, and the top ops
    of one trace."""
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
    return dict(
        source=where,
        busy_ms_per_call=busy / calls / 1e3,
        kernel_ms_per_call=total / calls / 1e3,
        kernels_per_call=len(ops) / calls,
        by_kind_share={k: v / total for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])},
        by_scope_ms_per_call={
            k: v / calls / 1e3 for k, v in sorted(by_scope.items(), key=lambda kv: -kv[1])[:top]
        },
        top_ops=[
            dict(name=n, ms_per_call=d / calls / 1e3, count_per_call=c / calls, share=d / total)
            for n, (d, c) in ranked
        ],
    )


def compiled_memory(compiled) -> dict:
    """GiB of a compiled program's buffers: scratch (temp), arguments, outputs, aliased."""
    m = compiled.memory_analysis()
    fields = {
        "temp_gib": "temp_size_in_bytes",
        "argument_gib": "argument_size_in_bytes",
        "output_gib": "output_size_in_bytes",
        "alias_gib": "alias_size_in_bytes",
    }
    return {k: getattr(m, attr) / GIB for k, attr in fields.items() if hasattr(m, attr)}


def _trace(fn, calls: int, log_dir: str) -> tuple[dict, str]:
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


def run(own: dict, overrides: list[str]) -> dict:
    """Time and profile both updates; returns the JSON-able result."""
    cfg = config_lib.compose(overrides)
    import envs  # the env only gives the action size; no physics runs here

    action_size = envs.make(cfg.env.name, num_envs=1, image_size=0).action_size
    agent = Agent(dataclasses.replace(cfg.agent, action_size=action_size))
    key = jax.random.key(0)
    make_batch = lambda k: synthetic_batch(agent.config, k, cost_estimate=0.0)
    update_behaviour = lambda s, p, b, k: agent.update_behaviour(s, p, b, (k, k, k))
    memory_only = own["memory_only"]
    if memory_only:  # shapes only: nothing is allocated or run
        state = jax.eval_shape(agent.init, key)
        batch = jax.eval_shape(make_batch, jax.random.key(1))
    else:
        state = jax.jit(agent.init)(key)
        batch = make_batch(jax.random.key(1))
    start = time.perf_counter()
    world_model = jax.jit(agent.update_world_model).lower(state, batch, key).compile()
    wm_compile = time.perf_counter() - start
    if memory_only:  # the posterior's shapes, as the compiled program returns it
        posterior = world_model.out_info[1]
    else:
        _, posterior, _ = jax.block_until_ready(world_model(state, batch, key))
    start = time.perf_counter()
    behaviour = jax.jit(update_behaviour).lower(state, posterior, batch, key).compile()
    beh_compile = time.perf_counter() - start
    memory = {"world_model": compiled_memory(world_model), "behaviour": compiled_memory(behaviour)}
    dev = jax.devices()[0]
    header = dict(
        benchmark="profile_train",
        device=getattr(dev, "device_kind", dev.platform),
        backend=jax.default_backend(),
        jax=jax.__version__,
        overrides=overrides,
        batch=[agent.config.batch_length, agent.config.batch_size],
        memory_only=memory_only,
    )
    if memory_only:
        compile_s = {"world_model": wm_compile, "behaviour": beh_compile}
        return dict(header, **{n: dict(compile_s=compile_s[n], memory=memory[n]) for n in memory})
    parts = {
        "world_model": (
            lambda: world_model(state, batch, key)[2],
            wm_compile,
        ),
        "behaviour": (
            lambda: behaviour(state, posterior, batch, key)[1],
            beh_compile,
        ),
    }
    result = {}
    for name, (fn, compile_s) in parts.items():
        timing = timed(fn, max(5, own["repeats"]))
        wall_ms = timing["median_s"] * 1e3
        result[name] = dict(
            compile_s=compile_s,
            wall_ms=wall_ms,
            wall_p10_ms=timing["p10_s"] * 1e3,
            wall_p90_ms=timing["p90_s"] * 1e3,
            memory=memory[name],
        )
        if own["trace"]:
            trace, path = _trace(fn, own["repeats"], os.path.join(own["trace_dir"], name))
            summary = summarise_trace(trace, own["repeats"])
            summary["trace"] = path
            result[name]["idle_ms"] = max(0.0, wall_ms - summary["busy_ms_per_call"])
            result[name].update(summary)
    return dict(header, **result)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    own, overrides = parse(sys.argv[1:] if argv is None else argv)
    result = run(own, overrides)
    print(f"\nUpdates on {result['device']} ({' '.join(overrides)}), batch T×B = {result['batch']}")
    for name in ("world_model", "behaviour"):
        r = result[name]
        mem = r["memory"]
        print(
            f"  {name}: compiled in {r['compile_s']:.1f} s; scratch {mem['temp_gib']:.2f} GiB, "
            f"arguments {mem['argument_gib']:.2f} GiB, outputs {mem['output_gib']:.2f} GiB"
        )
        if result["memory_only"]:
            continue
        if "busy_ms_per_call" not in r:  # trace=false
            print(
                f"  {name}: {r['wall_ms']:.1f} ms wall (p10 {r['wall_p10_ms']:.1f}, "
                f"p90 {r['wall_p90_ms']:.1f})"
            )
            continue
        print(
            f"  {name}: {r['wall_ms']:.1f} ms wall, {r['busy_ms_per_call']:.1f} ms device busy, "
            f"{r['kernels_per_call']:.0f} kernels"
        )
        kinds = ", ".join(f"{k} {v:.0%}" for k, v in r["by_kind_share"].items())
        print(f"    by kind: {kinds}")
        for scope, ms in list(r["by_scope_ms_per_call"].items())[:6]:
            print(f"    {ms:8.2f} ms  {scope[:96]}")
        for op in r["top_ops"][:8]:
            print(
                f"    {op['ms_per_call']:8.2f} ms  ×{op['count_per_call']:<6.0f} {op['name'][:90]}"
            )
    default = os.path.join("benchmarks", "results", f"profile_train_{result['backend']}.json")
    bench_train.save(own["out"] or default, result)


if __name__ == "__main__":
    main()
