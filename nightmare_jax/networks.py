"""Network definitions: the only file that imports flax.linen.

CNN encoder/decoder with LayerNorm + SiLU, the GRU-LN core and latent heads of the RSSM, and ELU
MLPs for the reward/cost/continue heads, actors, critics and discriminator. Parameters are float32;
the `dtype` field sets the activation dtype (bfloat16 for mixed precision). Everything outside this
file sees only `init` / `apply`.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nightmare_jax.config import DECODER_UPSAMPLE_CHOICES


class Encoder(nn.Module):
    """uint8[..., S, S, 3] image → f32 embedding[..., F] through `num_layers` stride-2 convs."""

    depth: int
    num_layers: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        lead = image.shape[:-3]
        x = image.reshape((-1,) + image.shape[-3:]).astype(self.dtype) / 255.0 - 0.5
        for i in range(self.num_layers):
            x = nn.Conv(self.depth * 2**i, (4, 4), strides=2, padding="SAME", dtype=self.dtype)(x)
            x = nn.silu(nn.LayerNorm(dtype=self.dtype)(x))
        return x.reshape(lead + (-1,))


# The 4×4 transposed conv at stride 2, padding SAME (lax pads the 2×-dilated input by 2 on each
# side): output row 2p + a (parity a) reads input row p + d, d ∈ {-1, 0, 1}, through kernel row
# k = 2d + 2 - a where 0 <= k < 4 (else that offset has no tap). Columns alike.
_TAPS = np.array([[2 * d + 2 - a for a in (0, 1)] for d in (-1, 0, 1)])  # [3 offsets, 2 parities]
_TAP_INDEX = np.clip(_TAPS, 0, 3)
_TAP_OK = (_TAPS >= 0) & (_TAPS < 4)
# [dy, ay, dx, ax]: both the row and the column offset have a tap.
_TAP_OK_2D = _TAP_OK[:, :, None, None] & _TAP_OK[None, None, :, :]


class SubpixelConvTranspose(nn.Module):
    """nn.ConvTranspose(features, (4, 4), strides=(2, 2)) (padding SAME, the same `kernel` and
    `bias` parameters and initialisers) computed as one matmul: [N, H, W, C] → [N, 2H, 2W, O].

    Each input pixel's 3×3 neighbourhood (9·C numbers) times the kernel's taps rearranged per
    output parity (a sub-pixel convolution: 4·O outputs, the 2×2 output pixels it covers), then
    depth-to-space. Its kernel gradient is a plain matmul, where the convolution's backward for
    the decoder's last layer ran as one cuDNN kernel on one thread block (README, Benchmarks).
    """

    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (4, 4, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        # m[dy, ay, dx, ax, c, o] = kernel[2dy + 2 - ay, 2dx + 2 - ax, c, o], zero where no tap.
        m = kernel[_TAP_INDEX][:, :, _TAP_INDEX]
        m = jnp.where(_TAP_OK_2D[..., None, None], m, 0.0)
        # → [(dy, dx, c), (ay, ax, o)]
        m = m.transpose(0, 2, 4, 1, 3, 5).reshape(9 * c, 4 * self.features)
        x = x.astype(self.dtype)
        padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        patches = jnp.concatenate(
            [padded[:, dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)], -1
        )
        y = patches @ m.astype(self.dtype)  # [N, H, W, (ay, ax, o)]
        y = y.reshape(n, h, w, 2, 2, self.features).transpose(0, 1, 3, 2, 4, 5)
        return y.reshape(n, 2 * h, 2 * w, self.features) + bias.astype(self.dtype)


class Decoder(nn.Module):
    """Latent features[..., F] → image mean[..., S, S, 3] in [-0.5, 0.5] space (MSE target)."""

    depth: int
    num_layers: int
    dtype: jnp.dtype = jnp.float32
    upsample: str = "conv"  # the last layer: "conv" (nn.ConvTranspose) or "matmul" (Subpixel…)

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        lead = features.shape[:-1]
        channels = self.depth * 2 ** (self.num_layers - 1)
        x = nn.Dense(4 * 4 * channels, dtype=self.dtype)(features.astype(self.dtype))
        x = x.reshape((-1, 4, 4, channels))
        for i in reversed(range(self.num_layers - 1)):
            x = nn.ConvTranspose(self.depth * 2**i, (4, 4), strides=(2, 2), dtype=self.dtype)(x)
            x = nn.silu(nn.LayerNorm(dtype=self.dtype)(x))
        # The same parameter name either way, so checkpoints load under both.
        last = f"ConvTranspose_{self.num_layers - 1}"
        if self.upsample == "matmul":
            x = SubpixelConvTranspose(3, dtype=self.dtype, name=last)(x)
        elif self.upsample == "conv":
            x = nn.ConvTranspose(3, (4, 4), strides=(2, 2), dtype=self.dtype, name=last)(x)
        else:
            raise ValueError(
                f"Decoder.upsample must be one of {DECODER_UPSAMPLE_CHOICES}, got {self.upsample!r}"
            )
        return x.reshape(lead + x.shape[1:]).astype(jnp.float32)


# The same networks (same parameters, same outputs) with their activations recomputed in the
# backward pass instead of stored: only each call's input is kept (world_model.remat).
RematEncoder = nn.remat(Encoder)
RematDecoder = nn.remat(Decoder)


class RecurrentCore(nn.Module):
    """h_t = GRU-LN(h_{t-1}, in(z_{t-1}, a_{t-1})) in DreamerV3's form; f32[..., deter]."""

    deter: int
    hidden: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, deter: jax.Array, stoch: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([stoch, action], -1).astype(self.dtype)
        x = nn.silu(nn.LayerNorm(dtype=self.dtype)(nn.Dense(self.hidden, dtype=self.dtype)(x)))
        h = deter.astype(self.dtype)
        parts = nn.Dense(3 * self.deter, dtype=self.dtype)(jnp.concatenate([x, h], -1))
        parts = nn.LayerNorm(dtype=self.dtype)(parts).astype(jnp.float32)
        reset, candidate, update = jnp.split(parts, 3, axis=-1)
        reset = jax.nn.sigmoid(reset)
        candidate = jnp.tanh(reset * candidate)
        # The −1 bias keeps the state mostly unchanged at init: long memory from the start.
        update = jax.nn.sigmoid(update - 1.0)
        return update * candidate + (1 - update) * deter.astype(jnp.float32)


class LatentHead(nn.Module):
    """Inputs[..., F] → logits f32[..., stoch, classes] of the prior or posterior."""

    hidden: int
    stoch: int
    classes: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Dense(self.hidden, dtype=self.dtype)(x.astype(self.dtype))
        x = nn.silu(nn.LayerNorm(dtype=self.dtype)(x))
        x = nn.Dense(self.stoch * self.classes, dtype=self.dtype)(x)
        return x.reshape(x.shape[:-1] + (self.stoch, self.classes)).astype(jnp.float32)


class MLP(nn.Module):
    """ELU MLP (the paper's choice) with `layers` × `units` hidden units → f32[..., out]."""

    units: int
    layers: int
    out: int
    zero_init_out: bool = False  # DreamerV3: zero output for value/reward heads, stable start
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, *inputs: jax.Array) -> jax.Array:
        x = jnp.concatenate([i.astype(self.dtype) for i in inputs], -1)
        for _ in range(self.layers):
            x = nn.elu(nn.Dense(self.units, dtype=self.dtype)(x))
        init = nn.initializers.zeros if self.zero_init_out else nn.initializers.lecun_normal()
        return nn.Dense(self.out, dtype=self.dtype, kernel_init=init)(x).astype(jnp.float32)


def init_params(module: nn.Module, key: jax.Array, *example_inputs: jax.Array) -> dict:
    """Parameters of `module` for inputs shaped like `example_inputs` (a pytree of f32)."""
    return module.init(key, *example_inputs)["params"]


def apply(module: nn.Module, params: dict, *inputs: jax.Array) -> jax.Array:
    """module(inputs) with the given parameters."""
    return module.apply({"params": params}, *inputs)
