"""Benchmark: throughput of the full training loop and where its time goes.

    python -m experiments.bench_train [env=point_circle1] [preset=default] [epochs=3] [out=PATH]
                                      [any experiments.run override, e.g. num_envs=256]

Builds exactly what `python -m experiments.run` builds (same config, same pmapped epoch function),
runs the random prefill, then times whole epochs of collection with the shield + updates, and
reports env steps/s and updates/s end to end. The split times, on the same shapes and the same
device: a collection-only epoch (shield policy, no updates), one world-model update, and one
behaviour update (both actors and critics, the discriminator and the Lagrange multiplier).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np

from experiments import cli
from experiments import config as config_lib
from experiments import loop as loop_lib
from experiments import replay as replay_lib
from experiments import train as train_lib
from experiments.bench_lookahead import timed
from nightmare_jax import Agent, parallel

OWN_KEYS = {"epochs": 3, "out": None}


def parse(
    argv: list[str], own_keys: dict = OWN_KEYS, program: str = "bench_train"
) -> tuple[dict, list[str]]:
    """Split the program's own keys (default: this one's, epochs and out; an int default makes an
    int key, a bad value an error that names it) from the run overrides, which go on to Hydra
    with env=point_circle1 and preset=default unless set."""
    casts = cli.casts_from_defaults(own_keys)
    overrides: list[str] = []
    try:
        own = {**own_keys, **cli.parse_pairs(argv, casts, program=program, rest=overrides)}
    except cli.ArgumentError as error:
        raise SystemExit(str(error)) from None
    if not any(a.startswith("env=") for a in overrides):
        overrides.append("env=point_circle1")
    if not any(a.startswith("preset=") for a in overrides):
        overrides.append("preset=default")
    return own, overrides


def seconds(fn, repeats: int) -> float:
    """Median wall seconds of fn() after one warm-up call."""
    return timed(fn, repeats)["median_s"]


def check_xla_flags(cfg: config_lib.RunConfig, program: str) -> None:
    """Exit naming the flag when `deterministic` / `triton_gemm` ask for XLA flags this process
    did not start with (only experiments.run sets them; here XLA_FLAGS must)."""
    try:
        train_lib.check_xla_flags(cfg)
    except config_lib.ConfigError as err:
        raise SystemExit(f"{program}: {err}") from None


def run(own: dict, overrides: list[str]) -> dict:
    """Time the loop; returns the JSON-able result."""
    cfg = config_lib.compose(overrides)
    check_xla_flags(cfg, "bench_train")
    run = train_lib.Run(cfg)
    spec = run.spec
    state = run.init_state(cfg.seed)

    start = time.perf_counter()
    state, metrics = run.epoch(state)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start
    while int(np.asarray(metrics["train/updated"])[0]) == 0:  # prefill until updates start
        state, metrics = run.epoch(state)

    counters = jax.device_get(state.counters)
    start = time.perf_counter()
    for _ in range(own["epochs"]):
        state, metrics = run.epoch(state)
    jax.block_until_ready(metrics)
    loop_s = time.perf_counter() - start
    after = jax.device_get(state.counters)
    env_steps = int(np.asarray(after.env_steps)[0] - np.asarray(counters.env_steps)[0])
    updates = int(np.asarray(after.updates)[0] - np.asarray(counters.updates)[0])

    # Split: the same epoch with no updates, and the two update halves on one device's batch.
    collect_spec = dataclasses.replace(spec, updates=0)
    collect_epoch = parallel.pmap(
        loop_lib.make_epoch(run.env, run.agent, collect_spec), axis_name=loop_lib.AXIS
    )
    collect_s = seconds(lambda: collect_epoch(state)[1], 2)

    agent = Agent(run.agent.config)  # one device, no collectives
    one = jax.tree.map(lambda x: x[0], state)
    key = jax.random.PRNGKey(0)
    batch = replay_lib.sample(one.replay, key, spec.batch_per_device, spec.batch_length)
    batch["cost_estimate"] = np.float32(0.0)
    world_model = jax.jit(agent.update_world_model)
    _, posterior, _ = world_model(one.agent_state, batch, key)

    behaviour = jax.jit(lambda s, p, k: agent.update_behaviour(s, p, batch, (k, k, k)))
    wm_s = seconds(lambda: world_model(one.agent_state, batch, key)[2], 5)
    beh_s = seconds(lambda: behaviour(one.agent_state, posterior, key)[1], 5)

    epoch_s = loop_s / own["epochs"]
    updates_per_epoch = spec.iterations * spec.updates
    split = {
        "collection_s": collect_s,
        "world_model_s": wm_s * updates_per_epoch,
        "behaviour_s": beh_s * updates_per_epoch,
    }
    # Negative when the separately timed parts overlap or fuse inside the one-program epoch.
    split["other_s"] = epoch_s - sum(split.values())
    dev = jax.devices()[0]
    return dict(
        benchmark="train",
        device=getattr(dev, "device_kind", dev.platform),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        num_devices=jax.device_count(),
        backend=jax.default_backend(),
        overrides=overrides,
        config=config_lib.to_dict(cfg),
        spec=dataclasses.asdict(spec),
        compile_s=compile_s,
        epoch_s=epoch_s,
        env_steps_per_s=env_steps / loop_s,
        updates_per_s=updates / loop_s,
        train_ratio=spec.train_ratio,
        world_model_update_s=wm_s,
        behaviour_update_s=beh_s,
        split_per_epoch=split,
    )


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    own, overrides = parse(sys.argv[1:] if argv is None else argv)
    result = run(own, overrides)
    print(f"\nTraining loop on {result['device']} ×{result['num_devices']} ({' '.join(overrides)})")
    print(f"  env steps/s      {result['env_steps_per_s']:12,.0f}")
    ratio = f"(train ratio {result['train_ratio']:.3g})"
    print(f"  updates/s        {result['updates_per_s']:12,.2f}  {ratio}")
    print(
        f"  epoch            {result['epoch_s']:12.3f} s   (first call incl. compile "
        f"{result['compile_s']:.1f} s)"
    )
    for name, value in result["split_per_epoch"].items():
        share = value / result["epoch_s"]
        print(f"  {name:16s} {value:12.3f} s   {share:6.1%}")
    save(
        own["out"] or os.path.join("benchmarks", "results", f"train_{result['backend']}.json"),
        result,
    )


def save(out: str, result: dict) -> None:
    """Write a benchmark's result as JSON to out (folders made as needed) and say where."""
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"saved {out}")


if __name__ == "__main__":
    main()
