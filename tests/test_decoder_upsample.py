"""The decoder's last layer as one matmul (decoder_upsample=matmul) is flax's ConvTranspose."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nightmare_jax import networks
from nightmare_jax.config import AgentConfig, WorldModelConfig
from nightmare_jax.testing import assert_trees_close


@pytest.mark.parametrize("layers", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_same_parameters_outputs_and_gradients(layers):
    features = jax.random.normal(jax.random.key(0), (3, 2, 24))
    conv = networks.Decoder(8, layers, upsample="conv")
    matmul = networks.Decoder(8, layers, upsample="matmul")
    params = conv.init(jax.random.key(1), features)
    # Same names, shapes and initial values: checkpoints load under either.
    other = matmul.init(jax.random.key(1), features)
    assert jax.tree.structure(params) == jax.tree.structure(other)
    jax.tree.map(np.testing.assert_array_equal, params, other)
    size = 4 * 2**layers
    # Each form's output and gradient as one jitted program (eagerly, every op of the forward
    # and backward pass compiles a program of its own: seconds on a cold cache).
    y_conv = jax.jit(conv.apply)(params, features)
    y_matmul = jax.jit(matmul.apply)(params, features)
    assert y_conv.shape == y_matmul.shape == (3, 2, size, size, 3)
    np.testing.assert_allclose(y_matmul, y_conv, atol=1e-5)

    def loss(module):
        return lambda p: jnp.sum(jnp.sin(3 * module.apply(p, features)))

    g_conv = jax.jit(jax.grad(loss(conv)))(params)
    g_matmul = jax.jit(jax.grad(loss(matmul)))(params)
    # rtol=1e-7: np.testing.assert_allclose's default, as before.
    assert_trees_close(g_matmul, g_conv, rtol=1e-7, atol=1e-5, atol_per_leaf_scale=True)


def test_bias_and_every_tap_matter():
    """A kernel with one non-zero tap at each position: both forms place it at the same pixels."""
    x = jax.random.normal(jax.random.key(2), (1, 3, 3, 2))
    conv = networks.SubpixelConvTranspose(1)
    params = conv.init(jax.random.key(3), x)
    for ky in range(4):
        for kx in range(4):
            kernel = jnp.zeros((4, 4, 2, 1)).at[ky, kx, 1, 0].set(1.0)
            p = {"params": {"kernel": kernel, "bias": jnp.array([0.25])}}
            want = jax.lax.conv_transpose(
                x, kernel, (2, 2), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
            )
            np.testing.assert_allclose(conv.apply(p, x), want + 0.25, atol=1e-6)
    assert params["params"]["kernel"].shape == (4, 4, 2, 1)


def test_bfloat16_close():
    features = jax.random.normal(jax.random.key(4), (2, 16))
    conv = networks.Decoder(8, 3, jnp.bfloat16, "conv")
    matmul = networks.Decoder(8, 3, jnp.bfloat16, "matmul")
    params = conv.init(jax.random.key(5), features)
    y_conv, y_matmul = conv.apply(params, features), matmul.apply(params, features)
    assert y_matmul.dtype == jnp.float32
    np.testing.assert_allclose(y_matmul, y_conv, atol=0.05)


def test_config_refuses_unknown_value():
    with pytest.raises(ValueError, match="decoder_upsample"):
        WorldModelConfig(decoder_upsample="pixelshuffle")
    cfg = AgentConfig(world_model=WorldModelConfig(decoder_upsample="matmul"))
    assert cfg.world_model.decoder_upsample == "matmul"
