"""Env throughput: `python -m experiments.bench_env [--quick] [--out PATH]`.

For each robot, with pixels (64x64 `vision` camera) and without (`image_size=0`), and for N = 1,
16, 256, ... up to 16384 (stopping at the first out-of-memory), times a jitted `lax.scan` of env
steps with random actions after compilation, and reports env steps/s (N x steps / s). Saves JSON
under benchmarks/results/ with the device and the ratio to the original's ≈310 vision steps/s (one
CPU core, ../shared/anchors.md). `--quick` runs tiny sizes (about a minute on a 2-core CPU).
"""

import argparse
import datetime
import itertools
import json
import os
import time

import jax

import envs

ORIGINAL_VISION_STEPS_PER_S = 310.0
FULL_SIZES = (1, 16, 256, 1024, 4096, 16384)
QUICK_SIZES = (4,)


def _rollout_fn(env, steps: int):
    """Jitted (state, key) -> state after `steps` env steps with uniform random actions."""

    def body(state, key):
        action = jax.random.uniform(key, (env.num_envs, env.action_size), minval=-1.0, maxval=1.0)
        return env.step(state, action), None

    @jax.jit
    def rollout(state, key):
        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    return rollout


def measure(
    name: str, num_envs: int, image_size: int, steps: int, ls_iterations: int = envs.LS_ITERATIONS
) -> dict:
    """Env steps/s of `steps` scanned steps of `num_envs` envs (compile time reported apart)."""
    env = envs.make(name, num_envs=num_envs, image_size=image_size, ls_iterations=ls_iterations)
    rollout = _rollout_fn(env, steps)
    state = env.reset(jax.random.PRNGKey(0))
    start = time.perf_counter()
    state = jax.block_until_ready(rollout(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    state = jax.block_until_ready(rollout(state, jax.random.PRNGKey(2)))
    run_s = time.perf_counter() - start
    rate = num_envs * steps / run_s
    return {
        "env": name,
        "pixels": image_size > 0,
        "image_size": image_size,
        "num_envs": num_envs,
        "steps": steps,
        "ls_iterations": ls_iterations,
        "seconds": run_s,
        "first_call_seconds": compile_s,
        "env_steps_per_s": rate,
        "ratio_vs_original_vision": rate / ORIGINAL_VISION_STEPS_PER_S,
    }


def _is_oom(err: Exception) -> bool:
    text = str(err).lower()
    return "resource_exhausted" in text or "out of memory" in text or "oom" in text


def _save(out: str, device, args, results: list[dict]) -> None:
    """Write the JSON of the rows measured so far."""
    names = args.envs.split(",")
    best = {
        name: max(
            (r["env_steps_per_s"] for r in results if r["env"] == name and r["pixels"]),
            default=None,
        )
        for name in names
    }
    payload = {
        "device": device.device_kind,
        "platform": device.platform,
        "jax": jax.__version__,
        "quick": args.quick,
        "original_vision_steps_per_s": ORIGINAL_VISION_STEPS_PER_S,
        "best_pixel_steps_per_s": best,
        "results": results,
    }
    with open(out, "w") as f:
        json.dump(payload, f, indent=2)


def main() -> None:
    """Run the sweep, print a table and save the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, about a minute on CPU")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/results/...)")
    parser.add_argument("--envs", default="point_circle1,car_circle1")
    parser.add_argument("--sizes", default=None, help="comma-separated N (default: the sweep)")
    parser.add_argument("--image-sizes", default=None, help="comma-separated, 0 = no pixels")
    parser.add_argument(
        "--ls-iterations",
        default=str(envs.LS_ITERATIONS),
        help="comma-separated caps on MJX's line search (50: MuJoCo's default)",
    )
    args = parser.parse_args()
    cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
    jax.config.update("jax_compilation_cache_dir", cache)

    sizes = QUICK_SIZES if args.quick else FULL_SIZES
    steps = 10 if args.quick else 100
    image_sizes = (16, 0) if args.quick else (64, 0)
    if args.sizes:
        sizes = tuple(int(n) for n in args.sizes.split(","))
    if args.image_sizes:
        image_sizes = tuple(int(n) for n in args.image_sizes.split(","))
    device = jax.devices()[0]
    results = []
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = args.out or os.path.join(
        "benchmarks", "results", f"bench_env_{device.platform}_{stamp}.json"
    )
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    print(f"device: {device.device_kind} ({device.platform}), jax {jax.__version__}")
    print(
        f"{'env':<14} {'pixels':>6} {'N':>6} {'steps/s':>12} {'x original':>11} {'1st call s':>10}"
    )
    caps = [int(n) for n in args.ls_iterations.split(",")]
    for name, cap, image_size in itertools.product(args.envs.split(","), caps, image_sizes):
        for num_envs in sizes:
            try:
                row = measure(name, num_envs, image_size, steps, cap)
            except Exception as err:  # noqa: BLE001 - stop the sweep at the first OOM
                if not _is_oom(err):
                    raise
                print(f"{name:<14} {image_size:>6} {num_envs:>6}  out of memory, stopping")
                break
            results.append(row)
            _save(out, device, args, results)  # after every row: a cut-off sweep keeps its rows
            print(
                f"{name:<14} {image_size:>6} {num_envs:>6} {row['env_steps_per_s']:>12.0f}"
                f" {row['ratio_vs_original_vision']:>11.1f} {row['first_call_seconds']:>10.1f}"
                f"  ls {cap}"
            )
    _save(out, device, args, results)
    print(f"saved {out}")


if __name__ == "__main__":
    main()
