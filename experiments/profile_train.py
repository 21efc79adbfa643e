"""Profile: where one world-model update and one behaviour update spend their device time.

    python -m experiments.profile_train [env=point_circle1] [preset=default] [repeats=3]
                                        [out=PATH] [trace_dir=DIR] [trace=true] [memory_only=false]
                                        [parts=world_model,behaviour]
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
`parts` names what is timed, comma-separated, of world_model, behaviour and train_step (the whole
`Agent.train_step`, both updates as one program, as the training loop runs them: its time against
the two parts' sum shows what XLA overlaps, e.g. with `agent.behaviour.pre_update_world_model`).
Prints a table and writes JSON (default benchmarks/results/profile_train_<backend>.json); the raw
traces stay under trace_dir (default /tmp/profile_train) for https://ui.perfetto.dev.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import jax

from experiments import bench_train, tracing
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
    "parts": "world_model,behaviour",
}
PARTS = ("world_model", "behaviour", "train_step")
GIB = 2**30


def parse(argv: list[str]) -> tuple[dict, list[str]]:
    """Split this program's keys (repeats, out, trace_dir) from the run overrides."""
    return bench_train.parse(argv, OWN_KEYS, program="profile_train")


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


def run(own: dict, overrides: list[str]) -> dict:
    """Time and profile the updates named by own["parts"]; returns the JSON-able result."""
    wanted = [p for p in own["parts"].split(",") if p]
    unknown = sorted(set(wanted) - set(PARTS))
    if unknown or not wanted:
        raise SystemExit(
            f"profile_train: parts={own['parts']!r}: unknown part(s) {unknown}; "
            f"give one or more of {', '.join(PARTS)}, comma-separated"
        )
    cfg = config_lib.compose(overrides)
    bench_train.check_xla_flags(cfg, "profile_train")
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
    compiled, compile_s = {}, {}

    def compile_part(name, fn, *args):
        start = time.perf_counter()
        compiled[name] = jax.jit(fn).lower(*args).compile()
        compile_s[name] = time.perf_counter() - start

    if {"world_model", "behaviour"} & set(wanted):  # behaviour runs on the world model's posterior
        compile_part("world_model", agent.update_world_model, state, batch, key)
        if memory_only:  # the posterior's shapes, as the compiled program returns it
            posterior = compiled["world_model"].out_info[1]
        else:
            _, posterior, _ = jax.block_until_ready(compiled["world_model"](state, batch, key))
        if "behaviour" in wanted:
            compile_part("behaviour", update_behaviour, state, posterior, batch, key)
    if "train_step" in wanted:
        compile_part("train_step", agent.train_step, state, batch, key)
    memory = {name: compiled_memory(compiled[name]) for name in wanted}
    dev = jax.devices()[0]
    header = dict(
        benchmark="profile_train",
        device=getattr(dev, "device_kind", dev.platform),
        backend=jax.default_backend(),
        jax=jax.__version__,
        overrides=overrides,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        batch=[agent.config.batch_length, agent.config.batch_size],
        memory_only=memory_only,
    )
    if memory_only:
        return dict(header, **{n: dict(compile_s=compile_s[n], memory=memory[n]) for n in memory})
    calls = {
        "world_model": lambda: compiled["world_model"](state, batch, key)[2],
        "behaviour": lambda: compiled["behaviour"](state, posterior, batch, key)[1],
        "train_step": lambda: compiled["train_step"](state, batch, key)[1],
    }
    result = {}
    for name in wanted:
        fn = calls[name]
        timing = timed(fn, max(5, own["repeats"]))
        wall_ms = timing["median_s"] * 1e3
        result[name] = dict(
            compile_s=compile_s[name],
            wall_ms=wall_ms,
            wall_p10_ms=timing["p10_s"] * 1e3,
            wall_p90_ms=timing["p90_s"] * 1e3,
            memory=memory[name],
        )
        if own["trace"]:
            log_dir = os.path.join(own["trace_dir"], name)
            result[name].update(tracing.profile(fn, own["repeats"], log_dir, wall_ms))
    return dict(header, **result)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    own, overrides = parse(sys.argv[1:] if argv is None else argv)
    result = run(own, overrides)
    print(f"\nUpdates on {result['device']} ({' '.join(overrides)}), batch T×B = {result['batch']}")
    for name in (p for p in PARTS if p in result):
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
