"""nightmare_jax.parallel.pmap on two fake CPU devices (a subprocess: XLA_FLAGS must be set before
JAX starts). Plain jax.pmap segfaults there when zero-size and non-empty arrays share a call."""

SCRIPT = """
import jax, jax.numpy as jnp, numpy as np
from nightmare_jax import parallel
tree = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "empty": np.zeros((2, 0, 4), np.int32)}
def fn(t):
    total = jax.lax.psum(t["x"].sum(), "d")
    return {"y": t["x"] * 2 + total, "empty": t["empty"], "new": jnp.zeros((0,), jnp.float32)}
out = parallel.pmap(fn, "d", donate_argnums=0)(tree)
assert out["empty"].shape == (2, 0, 4) and out["empty"].dtype == np.int32, out["empty"]
assert out["new"].shape == (2, 0)
np.testing.assert_allclose(np.asarray(out["y"]), np.arange(6).reshape(2, 3) * 2 + 15)
print("ok", jax.device_count())
"""


def test_pmap_with_zero_size_leaves_on_two_devices(run_on_two_devices):
    result = run_on_two_devices(["-c", SCRIPT], timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ok 2" in result.stdout
