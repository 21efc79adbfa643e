"""nightmare_jax.parallel.pmap on the suite's two fake CPU devices (conftest). Plain jax.pmap
segfaults there when zero-size and non-empty arrays share a call."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import parallel


def test_pmap_with_zero_size_leaves_on_two_devices():
    assert jax.device_count() == 2, jax.devices()
    tree = {
        "x": np.arange(6, dtype=np.float32).reshape(2, 3),
        "empty": np.zeros((2, 0, 4), np.int32),
    }

    def fn(t):
        total = jax.lax.psum(t["x"].sum(), "d")
        return {"y": t["x"] * 2 + total, "empty": t["empty"], "new": jnp.zeros((0,), jnp.float32)}

    out = parallel.pmap(fn, "d", donate_argnums=0)(tree)
    assert out["empty"].shape == (2, 0, 4) and out["empty"].dtype == np.int32, out["empty"]
    assert out["new"].shape == (2, 0)
    np.testing.assert_allclose(np.asarray(out["y"]), np.arange(6).reshape(2, 3) * 2 + 15)


@pytest.mark.parametrize("length", [1, 3])
def test_epoch_repeat_matches_scan(length):
    """loop._repeat (a length-1 step is called directly) gives what lax.scan gives."""
    from experiments import loop

    def step(carry, _):
        return carry * 2.0 + 1.0, {"x": carry, "y": jnp.stack([carry, -carry])}

    init = jnp.arange(3.0)
    want = jax.lax.scan(step, init, None, length=length)
    got = loop._repeat(step, init, length)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_precompile_compiles_once_for_a_later_call_on_two_devices():
    """`pmap(...).precompile(abstract(state))` compiles without running or donating; the later call
    on a state of that shape and sharding (an earlier pmap's output, as in the training loop)
    compiles nothing more and gives the same numbers."""
    import jax.monitoring

    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, *_, **__: (
            compiles.append(name) if name == "/jax/core/compile/backend_compile_duration" else None
        )
    )

    def step(t):
        return {"x": jnp.tanh(t["x"]) * 3.0 + jax.lax.pmean(t["x"], "d"), "empty": t["empty"]}

    first = parallel.pmap(step, "d", donate_argnums=0)
    later = parallel.pmap(lambda t: {**step(t), "x": step(t)["x"] - 1.0}, "d", donate_argnums=0)
    tree = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "empty": np.zeros((2, 0), np.int32)}
    state = first(tree)  # committed, pmap-sharded arrays, as an epoch's output
    shaped = parallel.abstract(state)
    before = len(compiles)
    later.precompile(shaped)
    assert len(compiles) > before  # it compiled
    assert not state["x"].is_deleted()  # and donated nothing
    x = np.asarray(state["x"])
    expected = np.tanh(x) * 3.0 + x.mean(axis=0) - 1.0
    before = len(compiles)
    out = later(state)
    assert len(compiles) == before, compiles[before:]
    np.testing.assert_allclose(np.asarray(out["x"]), expected, rtol=1e-6)
