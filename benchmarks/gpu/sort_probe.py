"""GPU probe: does jnp.percentile over a large flat array (the return normaliser's at batch 64)
hit the XLA shape error that stops batch-64 training? Prints one line per case."""

import sys

import jax
import jax.numpy as jnp


def case(n):
    x = jax.random.normal(jax.random.key(0), (15, n))

    def f(x):
        flat = x.reshape(15, -1)
        return jnp.percentile(flat, 5.0), jnp.percentile(flat, 95.0)

    try:
        lo, hi = jax.jit(f)(x)
        print(f"N={15 * n}: ok {float(lo):.3f} {float(hi):.3f}")
    except Exception as err:  # noqa: BLE001 - the probe reports any failure
        print(f"N={15 * n}: FAIL {type(err).__name__}: {str(err)[:160]}")
    try:
        g = jax.jit(jax.grad(lambda x: jnp.mean(x / jnp.maximum(1.0, -jnp.subtract(*f(x))))))(x)
        print(f"N={15 * n} grad: ok {float(g.sum()):.3f}")
    except Exception as err:  # noqa: BLE001
        print(f"N={15 * n} grad: FAIL {type(err).__name__}: {str(err)[:160]}")


def agent_update(batch_size):
    """Compile (and run once) the real train_step of the default AgentConfig at this batch."""
    import dataclasses

    from nightmare_jax import Agent, AgentConfig
    from nightmare_jax.testing import synthetic_batch

    config = dataclasses.replace(AgentConfig(), batch_size=batch_size)
    agent = Agent(config)
    state = agent.init(jax.random.key(0))
    batch = synthetic_batch(config, jax.random.key(1))
    try:
        out, _ = jax.jit(agent.train_step)(state, batch, jax.random.key(2))
        jax.block_until_ready(out)
        print(f"train_step B={batch_size}: ok")
    except Exception as err:  # noqa: BLE001
        print(f"train_step B={batch_size}: FAIL {type(err).__name__}: {str(err)[:200]}")


print(jax.devices()[0].device_kind, jax.__version__)
args = sys.argv[1:]
for n in [a for a in args if a.isdigit()] or ["1024", "2048", "4096"]:
    case(int(n))
for a in args:
    if a.startswith("agent="):
        agent_update(int(a.split("=")[1]))
