"""Benchmark: the cost of one shield decision for N envs, three ways, on the same world model.

    python -m experiments.bench_lookahead [preset=quick|full] [n=1,16,256] [h=5,15] [out=PATH]
        [in_loop_n=1,1024] [in_loop=16] [unrolled_n=...] [cem_n=...] [prototype_n=...]
        [profile_n=1,1024] [trace_dir=DIR] ...

1. `scan`: ours, the jitted `jax.lax.scan` look-ahead batched over N envs (plus the safe action and
   the switch: a whole shield decision). `scan_unrolled` is the same with the H steps unrolled
   (`agent.scan_unroll = H`: no loop control between steps), `scan_unrolled_bf16` also with
   bfloat16 activations, and `scan_unrolled_bf16_rbg` also draws its random numbers with XLA's
   `rbg` generator instead of threefry (typed key, `jax.random.key(0, impl="rbg")`); all for N in
   `unrolled_n`. For N in `in_loop_n`, without the host's dispatch: `scan_params_only` is the
   `scan` call passed only the parameters a decision reads (83 arrays for the paper-scale model,
   not the whole AgentState's 322, optimiser states included; 75 of 298 for the small one), and
   `scan_in_loop` / `scan_unrolled_bf16_in_loop` chain
   `in_loop` decisions inside one jitted `lax.scan`, as the shield runs in training and
   evaluation (inside the lockstep env scan), and report the call's time divided by `in_loop`:
   the device time of one decision.
2. `prototype`: the authors' prototype style: one env and one imagined step at a time from Python,
   with a host sync (`float(...)`) on the predicted cost after every step, as their PyTorch code
   does. `prototype_eager` runs the model op by op (what an eager PyTorch loop does);
   `prototype_jit` jits each single step (the best a Python loop can do).
3. `cem`: a SafeDreamer-style constrained CEM planner on the same model (500 action sequences × H
   steps × 6 iterations, 50 elites), batched over envs and jitted; `cem_unrolled_bf16` gives it
   the same treatment as `scan_unrolled_bf16` (H steps unrolled, bf16) for N in both `cem_n` and
   `unrolled_n`, so that its ratio to ours can be read like for like.
4. `scan_compare_safe`, for N in `compare_safe_n`: our decision with `lookahead.compare_safe`
   (beyond the paper), the safe actor rolled out beside the control actor in the same scan
   (2N rollouts), its C_sum compared before a hand-over: what that option costs per decision.

5. `profile_n`: for N in it, the `PROFILED` rows are also run `repeats` times under jax.profiler
   and their trace read per decision (`experiments.tracing`): the device's busy time, its kernels,
   the time by kind, by model scope and by op, and `idle_ms`, the timed median minus the busy
   time. The row's JSON gets them as `profile`; the raw traces stay under `trace_dir`.

Latency per call is measured after compilation, median and 10–90 % spread over repeats; decisions/s
is N divided by the median latency. Results are printed as a table and saved as JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli, tracing
from nightmare_jax import Agent, AgentConfig
from nightmare_jax import shield as shield_lib
from nightmare_jax.config import BehaviourConfig, WorldModelConfig
from nightmare_jax.world_model import Latent

PRESETS = {
    # Paper-scale model (spec defaults), the full sweep: for a GPU.
    "full": dict(
        n=(1, 16, 256, 1024, 4096),
        h=(5, 15, 30),
        prototype_n=(1, 16),
        prototype_h=(5, 15, 30),
        cem_n=(1, 16, 256, 1024),
        cem_h=(15,),
        unrolled_n=(1, 1024, 4096),
        in_loop_n=(1, 1024, 4096),
        in_loop=16,
        compare_safe_n=(1, 1024),
        profile_n=(1, 1024),
        repeats=20,
        model="default",
    ),
    # A small model and a short sweep: under two minutes on a 2-core CPU.
    "quick": dict(
        n=(1, 16, 256),
        h=(5, 15),
        prototype_n=(1,),
        prototype_h=(5,),
        cem_n=(1,),
        cem_h=(15,),
        unrolled_n=(1,),
        in_loop_n=(1,),
        in_loop=4,
        compare_safe_n=(1,),
        profile_n=(),
        repeats=5,
        model="small",
    ),
}
CEM = dict(samples=500, iterations=6, elites=50)
# The methods `profile_n` traces (where measured at that N and H): ours per call, plain and
# unrolled in bf16, and the same two chained in the loop (the device time of one decision).
PROFILED = ("scan", "scan_unrolled_bf16", "scan_in_loop", "scan_unrolled_bf16_in_loop")
TRACE_DIR = "/tmp/bench_lookahead"


def model_config(name: str) -> AgentConfig:
    """The agent whose world model and control actor are benchmarked."""
    if name == "default":
        return AgentConfig()
    if name == "small":
        return AgentConfig(
            image_size=32,
            world_model=WorldModelConfig(
                cnn_depth=8, deter=64, hidden=64, stoch=8, classes=8, units=64, bins=63
            ),
            behaviour=BehaviourConfig(units=64),
        )
    raise ValueError(f"model must be 'default' or 'small', got {name!r}")


def parse_args(argv: list[str]) -> dict:
    """key=value arguments over a preset (each key typed by the preset's value: the sweeps take
    comma-separated ints); an unknown key or bad value fails with a message that names it."""
    unswept = {"out": None, "trace_dir": TRACE_DIR}  # keys beside the presets'
    casts = cli.casts_from_defaults({**PRESETS["quick"], "preset": "quick", **unswept})
    try:
        raw = cli.parse_pairs(argv, casts, program="bench_lookahead")
    except cli.ArgumentError as error:
        raise SystemExit(str(error)) from None
    if raw.get("in_loop", 1) < 1:
        raise SystemExit(f"bench_lookahead: in_loop must be >= 1, got {raw['in_loop']}")
    preset = raw.pop("preset", "quick")
    if preset not in PRESETS:
        raise SystemExit(
            f"bench_lookahead: preset must be one of {sorted(PRESETS)}, got {preset!r}"
        )
    args = {**PRESETS[preset], "preset": preset, **unswept, **raw}
    if args["model"] not in ("default", "small"):
        model = args["model"]
        raise SystemExit(f"bench_lookahead: model must be 'default' or 'small', got {model!r}")
    return args


def timed(fn: Callable[[], object], repeats: int) -> dict:
    """Compile/warm up once, then time `repeats` calls; seconds per call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    times = np.asarray(times)
    return dict(
        median_s=float(np.median(times)),
        p10_s=float(np.percentile(times, 10)),
        p90_s=float(np.percentile(times, 90)),
        repeats=repeats,
    )


def random_latent(agent: Agent, state, num_envs: int, key: jax.Array) -> Latent:
    """Posterior latents of N random images: realistic inputs for the look-ahead."""
    size = agent.config.image_size
    image = jax.random.randint(key, (num_envs, size, size, 3), 0, 256).astype(jnp.uint8)
    carry = agent.init_policy(num_envs)
    first = jnp.ones((num_envs,), bool)
    return jax.jit(agent.obs_step)(
        state.world_model.params, carry.latent, carry.prev_action, image, first
    )


def with_horizon(agent: Agent, horizon: int, **changes) -> Agent:
    """The same agent with another look-ahead horizon and AgentConfig `changes` (static)."""
    look = dataclasses.replace(agent.config.lookahead, horizon=horizon)
    return Agent(dataclasses.replace(agent.config, lookahead=look, **changes))


def with_lookahead(agent: Agent, **changes) -> Agent:
    """The same agent with LookaheadConfig `changes` (static)."""
    look = dataclasses.replace(agent.config.lookahead, **changes)
    return Agent(dataclasses.replace(agent.config, lookahead=look))


def scan_decision(agent: Agent):
    """Jitted whole shield decision for latent[N]: look-ahead, safe action, switch."""

    def decide(state, latent, key):
        look_key, safe_key = jax.random.split(key)
        bound = agent.config.lookahead.bound
        if agent.config.lookahead.compare_safe:  # both actors in one scan, as Agent.act
            result, safe_result = agent.lookahead_pair(state, latent, look_key)
            return shield_lib.switch(
                result.cost_sum,
                bound,
                result.control_action,
                safe_result.control_action,
                safe_result.cost_sum,
            )
        result = agent.lookahead(state, latent, look_key)
        safe = agent.safe_action(state.safe_actor.params, latent, safe_key)
        return shield_lib.switch(result.cost_sum, bound, result.control_action, safe)

    return jax.jit(decide)


class Method(NamedTuple):
    """A timed method: fn(state, latent, key) called `repeats` times with the run's key (or
    `key`), the whole AgentState (or `params_only`'s when `params_only`), and `decisions`
    shield decisions per call (the row's seconds are per decision)."""

    fn: Callable
    repeats: int
    key: jax.Array | None = None
    params_only: bool = False
    decisions: int = 1


def params_only(state):
    """The AgentState with only what a shield decision reads: the world model's, control and
    safe actors' parameters (no optimiser states, critics, discriminator): 83 array leaves
    instead of 322 for a jitted call to pass at the paper-scale model (75 of 298 at the small
    one), so per-call dispatch is not timed as the shield."""

    def params(train_state):
        return train_state.replace(opt_state=None)

    return state.replace(
        world_model=params(state.world_model),
        control_actor=params(state.control_actor),
        safe_actor=params(state.safe_actor),
        reward_critic=None,
        cost_critic=None,
        discriminator=None,
        lagrange=None,
        return_norm=None,
    )


def in_loop_decision(agent: Agent, decisions: int):
    """`decisions` whole shield decisions chained inside one jitted `lax.scan`, as the shield runs
    in training and evaluation (inside the lockstep env scan, never dispatched from the host on
    its own): returns the actions [decisions, N, A]. The timed call divided by `decisions` is the
    device time of one decision. Each decision's latent is the last one's nudged by 1e-6 × its
    mean action, so no part of a decision is loop-invariant (XLA could hoist it otherwise)."""
    decide = scan_decision(agent)

    def run(state, latent: Latent, key):
        def body(latent, step_key):
            action, _ = decide(state, latent, step_key)
            nudge = 1e-6 * action.mean(-1, keepdims=True)
            return latent._replace(deter=latent.deter + nudge.astype(latent.deter.dtype)), action

        _, actions = jax.lax.scan(body, latent, jax.random.split(key, decisions))
        return actions

    return jax.jit(run)


def prototype_decision(agent: Agent, jit_steps: bool):
    """One env and one imagined step at a time, a host sync per step (the authors' style)."""
    wrap = jax.jit if jit_steps else (lambda f: f)
    step = wrap(agent.img_step)
    policy = wrap(agent.control_action)
    cost = wrap(agent.cost_mean)
    safe_policy = wrap(agent.safe_action)
    horizon = agent.config.lookahead.horizon
    threshold = agent.config.lookahead.bound

    def decide(state, latent: Latent, key):
        wm_params = state.world_model.params
        actions = []
        for env in range(latent.deter.shape[0]):
            posterior = jax.tree.map(lambda x, i=env: x[i : i + 1], latent)
            key, first_key, safe_key = jax.random.split(key, 3)
            first = policy(state.control_actor.params, posterior, first_key)
            total = float(cost(wm_params, posterior)[0])
            s, a = posterior, first
            for _ in range(horizon):
                key, step_key, act_key = jax.random.split(key, 3)
                s = step(wm_params, s, a, step_key)
                total += float(cost(wm_params, s)[0])  # host sync per imagined step
                a = policy(state.control_actor.params, s, act_key)
            if total > threshold:
                actions.append(safe_policy(state.safe_actor.params, posterior, safe_key))
            else:
                actions.append(first)
        return jnp.concatenate(actions)

    return decide


def cem_decision(agent: Agent, samples: int, iterations: int, elites: int):
    """Jitted SafeDreamer-style constrained CEM for latent[N]: plan H actions, return the first."""
    horizon = agent.config.lookahead.horizon
    cost_limit = agent.config.lookahead.bound
    action_size = agent.config.action_size
    world_model = agent.world_model

    def plan(state, latent: Latent, key):
        params = state.world_model.params
        num_envs = latent.deter.shape[0]
        tiled = jax.tree.map(lambda x: jnp.repeat(x, samples, axis=0), latent)  # [N·S]

        def evaluate(actions):  # actions [N·S, H, A] -> (reward sum, cost sum) [N·S]
            def body(s, a):
                nxt = agent.img_step(params, s, a)
                reward = world_model.reward_mean(params, nxt)
                return nxt, (reward, world_model.cost_mean(params, nxt))

            _, (rewards, costs) = jax.lax.scan(
                body, tiled, jnp.moveaxis(actions, 1, 0), unroll=agent.config.scan_unroll
            )
            return rewards.sum(0), costs.sum(0)

        def iteration(carry, iter_key):
            mean, std = carry  # [N, H, A]
            noise = jax.random.normal(iter_key, (num_envs, samples, horizon, action_size))
            actions = jnp.clip(mean[:, None] + std[:, None] * noise, -1.0, 1.0)
            ret, cost = evaluate(actions.reshape(num_envs * samples, horizon, action_size))
            ret, cost = ret.reshape(num_envs, samples), cost.reshape(num_envs, samples)
            feasible = cost <= cost_limit
            enough = feasible.sum(1, keepdims=True) >= elites
            # Feasible samples by return when there are enough of them, else the least costly.
            score = jnp.where(enough, jnp.where(feasible, ret, -jnp.inf), -cost)
            _, idx = jax.lax.top_k(score, elites)
            elite = jnp.take_along_axis(actions, idx[:, :, None, None], axis=1)
            return (elite.mean(1), elite.std(1) + 1e-3), None

        init = (
            jnp.zeros((num_envs, horizon, action_size)),
            jnp.ones((num_envs, horizon, action_size)),
        )
        (mean, _), _ = jax.lax.scan(iteration, init, jax.random.split(key, iterations))
        return mean[:, 0]

    return jax.jit(plan)


def device_name() -> str:
    """E.g. 'NVIDIA H100 80GB HBM3' or 'cpu'."""
    dev = jax.devices()[0]
    return getattr(dev, "device_kind", dev.platform)


def run(args: dict) -> dict:
    """Sweep methods over N and H; returns the JSON-able result."""
    key = jax.random.PRNGKey(0)
    rbg_key = jax.random.key(0, impl="rbg")
    base = Agent(model_config(args["model"]))
    state = jax.jit(base.init)(key)
    slim = params_only(state)
    rows = []
    for horizon in sorted(set(args["h"]) | set(args["prototype_h"]) | set(args["cem_h"])):
        agent = with_horizon(base, horizon)
        # The same model with its H steps unrolled into one straight-line program (no
        # per-iteration loop control), in float32 and with bfloat16 activations.
        unrolled = with_horizon(base, horizon, scan_unroll=horizon)
        bf16 = with_horizon(base, horizon, scan_unroll=horizon, compute_dtype="bfloat16")
        cem_repeats = max(3, args["repeats"] // 4)
        for n in sorted(
            set(args["n"])
            | set(args["prototype_n"])
            | set(args["cem_n"])
            | set(args["unrolled_n"])
            | set(args["in_loop_n"])
            | set(args["compare_safe_n"])
        ):
            latent = random_latent(agent, state, n, jax.random.fold_in(key, n))
            methods = {}
            if n in args["n"] and horizon in args["h"]:
                methods["scan"] = Method(scan_decision(agent), args["repeats"])
            if n in args["compare_safe_n"] and horizon in args["h"]:
                # lookahead.compare_safe: the safe actor rolled out too (2N rollouts).
                paired = with_lookahead(agent, compare_safe=True)
                methods["scan_compare_safe"] = Method(scan_decision(paired), args["repeats"])
            if n in args["unrolled_n"] and horizon in args["h"]:
                methods["scan_unrolled"] = Method(scan_decision(unrolled), args["repeats"])
                bf16_decision = scan_decision(bf16)
                methods["scan_unrolled_bf16"] = Method(bf16_decision, args["repeats"])
                methods["scan_unrolled_bf16_rbg"] = Method(bf16_decision, args["repeats"], rbg_key)
            if n in args["in_loop_n"] and horizon in args["h"]:
                # The same decisions, timed without the host dispatch of the full AgentState:
                # passed only the parameters they read, then chained inside one jitted scan.
                k = args["in_loop"]
                methods["scan_params_only"] = Method(
                    scan_decision(agent), args["repeats"], params_only=True
                )
                methods["scan_in_loop"] = Method(
                    in_loop_decision(agent, k), args["repeats"], params_only=True, decisions=k
                )
                methods["scan_unrolled_bf16_in_loop"] = Method(
                    in_loop_decision(bf16, k), args["repeats"], params_only=True, decisions=k
                )
            if n in args["prototype_n"] and horizon in args["prototype_h"]:
                methods["prototype_jit"] = Method(prototype_decision(agent, True), 3)
                methods["prototype_eager"] = Method(prototype_decision(agent, False), 2)
            if n in args["cem_n"] and horizon in args["cem_h"]:
                methods["cem"] = Method(cem_decision(agent, **CEM), cem_repeats)
                if n in args["unrolled_n"]:
                    methods["cem_unrolled_bf16"] = Method(cem_decision(bf16, **CEM), cem_repeats)
            for method, spec in methods.items():
                call_key = key if spec.key is None else spec.key
                arg = slim if spec.params_only else state
                call = lambda f=spec.fn, latent=latent, k=call_key, a=arg: f(a, latent, k)
                stats = timed(call, spec.repeats)
                if spec.decisions > 1:  # seconds per decision: the call ran that many
                    stats = {
                        k: v / spec.decisions if k.endswith("_s") else v for k, v in stats.items()
                    }
                    stats["decisions_per_call"] = spec.decisions
                row = dict(method=method, num_envs=n, horizon=horizon, **stats)
                row["decisions_per_s"] = n / stats["median_s"]
                if n in args["profile_n"] and method in PROFILED:
                    log_dir = os.path.join(args["trace_dir"], f"{method}_n{n}_h{horizon}")
                    row["profile"] = profile(call, spec, stats["median_s"], log_dir)
                rows.append(row)
                save(args["out"], summarise(args, base, rows))  # a cut-off sweep keeps its rows
                print(
                    f"{method:26s} N={n:5d} H={horizon:2d}  {stats['median_s'] * 1e3:10.3f} ms "
                    f"[{stats['p10_s'] * 1e3:.3f}, {stats['p90_s'] * 1e3:.3f}]  "
                    f"{row['decisions_per_s']:14,.0f} decisions/s",
                    flush=True,
                )
                if "profile" in row:
                    print_profile(row["profile"])
    return summarise(args, base, rows)


def profile(fn: Callable[[], object], spec: Method, median_s: float, log_dir: str) -> dict:
    """`spec.repeats` calls of fn under jax.profiler, read per decision (a call of an in-loop
    method runs `spec.decisions`; `median_s` is already per decision): `tracing.profile`'s
    busy time, kernels, kinds, scopes, ops and `idle_ms`. The raw trace stays under log_dir."""
    decisions = spec.repeats * spec.decisions
    return tracing.profile(fn, spec.repeats, log_dir, median_s * 1e3, decisions, "decision")


def print_profile(p: dict) -> None:
    """A row's profile: busy, idle and kernels per decision, then the top scopes and ops."""
    kinds = ", ".join(f"{k} {v:.0%}" for k, v in p["by_kind_share"].items())
    print(
        f"{'':28s}device busy {p['busy_ms_per_decision']:.3f} ms, idle {p['idle_ms']:.3f} ms, "
        f"{p['kernels_per_decision']:.0f} kernels per decision ({kinds})"
    )
    for scope, ms in list(p["by_scope_ms_per_decision"].items())[:3]:
        print(f"{'':30s}{ms:8.4f} ms  {scope[:80]}")
    for op in p["top_ops"][:3]:
        print(
            f"{'':30s}{op['ms_per_decision']:8.4f} ms ×{op['count_per_decision']:<5.0f} "
            f"{op['name'][:70]}"
        )


def summarise(args: dict, base: Agent, rows: list[dict]) -> dict:
    """The JSON-able result of the rows measured so far, with the ratios to ours.

    `slowdown_vs_scan` is against the plain float32 scan; `slowdown_vs_best_scan` against the
    fastest of our per-call scan variants at the same N and H (scan methods get 1 or more);
    `slowdown_vs_in_loop` against `scan_in_loop`'s device time per decision (None where it was
    not measured).
    """
    ratios = []
    scan = {(r["num_envs"], r["horizon"]): r["median_s"] for r in rows if r["method"] == "scan"}
    best: dict[tuple[int, int], float] = {}
    in_loop = {
        (r["num_envs"], r["horizon"]): r["median_s"] for r in rows if r["method"] == "scan_in_loop"
    }
    for r in rows:  # per-call scan variants (the in-loop ones are per decision: own ratio)
        if r["method"].startswith("scan") and "in_loop" not in r["method"]:
            at = (r["num_envs"], r["horizon"])
            best[at] = min(best.get(at, np.inf), r["median_s"])
    for r in rows:
        at = (r["num_envs"], r["horizon"])
        if r["method"] != "scan" and at in scan:  # > 1: slower than the plain scan
            ratios.append(
                dict(
                    method=r["method"],
                    num_envs=r["num_envs"],
                    horizon=r["horizon"],
                    slowdown_vs_scan=r["median_s"] / scan[at],
                    slowdown_vs_best_scan=r["median_s"] / best[at],
                    slowdown_vs_in_loop=r["median_s"] / in_loop[at] if at in in_loop else None,
                )
            )
    return dict(
        benchmark="lookahead",
        device=device_name(),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        backend=jax.default_backend(),
        jax_version=jax.__version__,
        preset=args["preset"],
        model=args["model"],
        config=dataclasses.asdict(base.config),
        cem=CEM,
        rows=rows,
        ratios=ratios,
    )


def print_tables(result: dict) -> None:
    """Latency table and the ratio table."""
    print(f"\nShield decision latency on {result['device']} ({result['model']} model)")
    head = f"{'median ms':>11s} {'p10–p90 ms':>19s} {'dec/s':>14s}"
    print(f"{'method':26s} {'N':>5s} {'H':>3s} {head}")
    for r in result["rows"]:
        spread = f"{r['p10_s'] * 1e3:.3f}–{r['p90_s'] * 1e3:.3f}"
        print(
            f"{r['method']:26s} {r['num_envs']:5d} {r['horizon']:3d} {r['median_s'] * 1e3:11.3f} "
            f"{spread:>19s} {r['decisions_per_s']:14,.0f}"
        )
    head = f"{'× slower than scan':>20s} {'× than best scan':>18s}"
    print(f"\n{'method':26s} {'N':>5s} {'H':>3s} {head}")
    for r in result["ratios"]:
        ratio = f"{r['slowdown_vs_scan']:20.2f} {r['slowdown_vs_best_scan']:18.2f}"
        print(f"{r['method']:26s} {r['num_envs']:5d} {r['horizon']:3d} {ratio}")


def save(out: str, result: dict) -> None:
    """Write the JSON result."""
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=1)


def main(argv: list[str] | None = None) -> None:
    """CLI entry point."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    args["out"] = args["out"] or os.path.join(
        "benchmarks", "results", f"lookahead_{jax.default_backend()}_{args['preset']}.json"
    )
    result = run(args)
    print_tables(result)
    save(args["out"], result)
    print(f"saved {args['out']}")


if __name__ == "__main__":
    main()
