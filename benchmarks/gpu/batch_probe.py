"""GPU probe: which program fails to compile at `agent.batch_size=64`, and from which batch on?

    python benchmarks/gpu/batch_probe.py [B ...] [parts] [pmap] [reduce]

For each batch size B (default 16 32 48 64) compiles (lower + compile, nothing run) the default
AgentConfig's jitted `train_step` and prints ok / FAIL with the seconds it took and the head and
tail of XLA's message. With `parts`, every B whose train_step failed also compiles its five
updates alone (world model; control actor + reward critic; safe actor + cost critic;
discriminator; Lagrange), the behaviour ones on the world model's posterior shapes, to name the
part that XLA rejects. With `pmap`, the pmapped train_step on one device too (the training epoch
uses that one). With `reduce`, first the behaviour losses' weighted means over [H, B·T] values
alone, forward and gradient (a suspect that turned out innocent).
What it found (H200, jax 0.11.2, with optax's `clip_by_global_norm`): B = 32 compiled (jit and
pmap); at B = 64 all five updates compiled alone but the whole train step (jit and pmap) failed
on `square(param f32[1])` inside optax's clip: "Expected instruction to have shape equal to f32[],
actual shape is f32[1]". With a dot-per-leaf global norm (now `nightmare_jax.optim`) the B = 64
jit train step compiled. Add `XLA_FLAGS=--xla_dump_to=DIR` around a failing case for its HLO.
"""

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp

from nightmare_jax import Agent, AgentConfig
from nightmare_jax.testing import synthetic_batch


def attempt(label: str, fn, *args, lower=None) -> bool:
    """Compile jitted fn on args (arrays or shape structs), or `lower()`'s program; print the
    outcome."""
    start = time.perf_counter()
    try:
        (lower() if lower else jax.jit(fn).lower(*args)).compile()
    except Exception as err:  # noqa: BLE001 - the probe reports any failure
        seconds = time.perf_counter() - start
        text = str(err)  # head: the check that failed; tail: the pass it failed after
        shown = text if len(text) <= 1500 else f"{text[:900]} [...] {text[-600:]}"
        print(f"{label}: FAIL after {seconds:.1f} s: {type(err).__name__}: {shown}")
        return False
    print(f"{label}: ok ({time.perf_counter() - start:.1f} s)")
    return True


def reduce_case(batch_size: int) -> None:
    """Weighted mean over [15, 64·B] and its gradient, as in control_loss / safe_loss."""
    shape = (15, 64 * batch_size)
    x = jax.random.normal(jax.random.key(0), shape)
    w = jax.random.uniform(jax.random.key(1), shape)
    loss = lambda x: (w * (x / jnp.maximum(1.0, x.max() - x.min()) + 1e-3 * x)).mean()
    attempt(f"B={batch_size} weighted mean over {shape}", loss, x)
    attempt(f"B={batch_size} its gradient", jax.grad(loss), x)


def probe(batch_size: int, parts: bool, pmap: bool) -> None:
    config = dataclasses.replace(AgentConfig(), batch_size=batch_size)
    agent = Agent(config)
    state = jax.eval_shape(agent.init, jax.random.key(0))
    batch = jax.eval_shape(lambda k: synthetic_batch(config, k), jax.random.key(1))
    key = jax.random.key(2)
    ok = attempt(f"B={batch_size} train_step", agent.train_step, state, batch, key)
    if pmap:
        stacked = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((1, *x.shape), x.dtype), (state, batch)
        )
        keys = jax.random.split(key, 1)
        # jax.pmap itself (parallel.pmap's CPU work-around for zero-size arrays has no .lower);
        # the same program the epoch runs on a GPU.
        step = jax.pmap(Agent(config, "devices").train_step, axis_name="devices")
        attempt(f"B={batch_size} pmap train_step", None, lower=lambda: step.lower(*stacked, keys))
    if ok or not parts:
        return
    attempt(f"B={batch_size} world model", agent.update_world_model, state, batch, key)
    posterior = jax.eval_shape(agent.update_world_model, state, batch, key)[1]
    for name in ("update_control", "update_safe", "update_discriminator"):
        attempt(f"B={batch_size} {name}", getattr(agent, name), state, posterior, key)
    attempt(f"B={batch_size} update_lagrange", agent.update_lagrange, state, batch["cost_estimate"])


if __name__ == "__main__":
    args = sys.argv[1:]
    print(jax.devices()[0].device_kind, jax.__version__)
    sizes = [int(a) for a in args if a.isdigit()] or [16, 32, 48, 64]
    if "reduce" in args:
        for size in sizes:
            reduce_case(size)
    for size in sizes:
        probe(size, "parts" in args, "pmap" in args)
