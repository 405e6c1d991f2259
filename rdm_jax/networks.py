"""Denoiser networks: the Diffuser / Decision-Diffuser temporal U-Net and inverse dynamics.

Layout is channels-last throughout: a trajectory batch is `[batch, horizon, transition_dim]`
and every 1-D convolution maps `[batch, length, in_channels] -> [batch, length', features]`.

Convolutions come in interchangeable implementations with the same parameters:

* `Conv1d(impl="im2col")` stacks the K shifted, zero-padded windows along channels and does
  one matmul; `impl="lax"` calls `lax.conv_general_dilated` (what `nn.Conv` does);
  `impl="auto"` takes im2col where XLA:CPU's conv has its slow path (input shorter than the
  kernel) and for 1x1 convs, lax elsewhere.
* `ConvTranspose1d(impl="phase")` splits the stride-s transposed conv into s output phases,
  each a sum of one matmul per kernel tap on a shifted view of the input (no zeros inserted);
  `impl="dilate"` inserts zeros and runs an im2col conv; `impl="lax"` is the lhs-dilated
  `lax.conv_general_dilated` (what `nn.ConvTranspose` does).

All paths of a layer share one parameter layout, so the choice is an execution detail: a model
trained with one path runs with another. `matmul_dtype=jnp.bfloat16` (U-Net and its conv
layers) rounds each conv's operands to bfloat16 and accumulates in float32, so only the
convolutions change precision (norms, Mish, embeddings and outputs stay in `dtype`); on CPUs
with AVX512_BF16 that makes batched forwards ~1.45x faster (docs/performance.md).
Defaults ("auto", "phase") were chosen from `benchmarks/bench_networks.py` on the 2-core
CPU for sampling (forwards); for training on CPU, `conv_impl="im2col"` measured faster
because the backward of `lax` convs is slow there (BUILD_NOTES.md has the numbers).
Parameter initialisation mirrors PyTorch's defaults (uniform ±1/√fan_in for weights and
biases), as in the reference implementation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

CONV_IMPLS = ("auto", "im2col", "lax")
UPSAMPLE_IMPLS = ("phase", "dilate", "lax")
DEFAULT_CONV_IMPL = "auto"
DEFAULT_UPSAMPLE_IMPL = "phase"
_DN = ("NWC", "WIO", "NWC")  # lax dimension numbers: channels-last input, [K, Cin, Cout] kernel.


def mish(x: jax.Array) -> jax.Array:
    """Mish activation, x · tanh(softplus(x)), elementwise, with one exp.

    tanh(log(1 + eˣ)) = n / (n + 2) with n = eˣ (eˣ + 2), so Mish needs one exp and one
    division instead of exp, log1p and tanh: 3.8x faster on XLA:CPU, the same function to
    float32 rounding (docs/design.md). Above x = 20, n / (n + 2) is 1 in float32
    and eˣ is clamped there, so no inf reaches the value or its gradient.
    """
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    return jnp.where(x > 20.0, x, x * n / (n + 2.0))


def _torch_uniform(fan_in: int):
    """PyTorch's default Linear/Conv init: U(-1/√fan_in, 1/√fan_in), for weights and biases."""
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def param_count(params: Any) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(np.prod(np.shape(leaf)) for leaf in jax.tree_util.tree_leaves(params)))


def check_horizon(horizon: int, dim_mults: Sequence[int]) -> None:
    """Raises ValueError unless `horizon` survives the U-Net's len(dim_mults)-1 halvings."""
    factor = 2 ** (len(dim_mults) - 1)
    if horizon <= 0 or horizon % factor:
        lower = (horizon // factor) * factor
        near = [h for h in (lower, lower + factor) if h > 0]
        raise ValueError(
            f"horizon {horizon} is not divisible by {factor} = 2**(len(dim_mults)-1) for "
            f"dim_mults={tuple(dim_mults)}; nearest valid horizons: {near}."
        )


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Transformer sinusoidal embedding of diffusion steps. t: [B] -> [B, dim] (sin ⊕ cos)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / (half - 1))
    args = t.astype(jnp.float32)[:, None] * freqs[None, :]  # [B, half]
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


def _windows(x: jax.Array, offsets: Sequence[int], length: int, stride: int) -> jax.Array:
    """Stacks x[:, q*stride + d] for q < length, d in offsets (zero outside) along channels.

    x: [B, L, C] -> [B, length, len(offsets) * C], offset-major.
    """
    left = max(0, -min(offsets))
    right = max(0, (length - 1) * stride + max(offsets) + 1 - x.shape[1])
    xp = jnp.pad(x, ((0, 0), (left, right), (0, 0)))
    cols = [
        lax.slice_in_dim(xp, d + left, d + left + (length - 1) * stride + 1, stride, axis=1)
        for d in offsets  # Static taps: unrolled at trace time, not a data loop.
    ]
    return cols[0] if len(cols) == 1 else jnp.concatenate(cols, axis=-1)


def _matmul(a: jax.Array, b: jax.Array, matmul_dtype: Any = None) -> jax.Array:
    """a [..., K] @ b [K, N]; with `matmul_dtype`, operands in that dtype and a float32 sum."""
    if matmul_dtype is None:
        return a @ b
    dims = (((a.ndim - 1,), (0,)), ((), ()))
    return lax.dot_general(
        a.astype(matmul_dtype), b.astype(matmul_dtype), dims, preferred_element_type=jnp.float32
    )


def _lax_conv(x, kernel, stride: int, pads, matmul_dtype: Any = None, lhs_dilation=None):
    """`lax.conv_general_dilated`, channels-last; with `matmul_dtype`, operands in that dtype
    and a float32 sum (returned in x's dtype)."""
    if matmul_dtype is None:
        return lax.conv_general_dilated(
            x, kernel, (stride,), pads, lhs_dilation=lhs_dilation, dimension_numbers=_DN
        )
    out = lax.conv_general_dilated(
        x.astype(matmul_dtype),
        kernel.astype(matmul_dtype),
        (stride,),
        pads,
        lhs_dilation=lhs_dilation,
        dimension_numbers=_DN,
        preferred_element_type=jnp.float32,
    )
    return out.astype(x.dtype)


def conv1d(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: int,
    impl: str,
    matmul_dtype: Any = None,
) -> jax.Array:
    """Cross-correlation with symmetric zero padding. x: [B, L, C], kernel: [K, C, O].

    Returns [B, (L + 2·padding − K) // stride + 1, O], identical to `nn.Conv` / torch Conv1d.
    With `matmul_dtype` (e.g. bfloat16) the operands are rounded to it and the products
    accumulate in float32; "auto" then takes im2col (XLA:CPU's fast bf16 path is its dot).
    """
    k, c, o = kernel.shape
    if impl == "auto":  # XLA:CPU's conv is slow when the input is shorter than the kernel.
        impl = "lax" if k > 1 and x.shape[1] >= k and matmul_dtype is None else "im2col"
    if impl == "lax":
        return _lax_conv(x, kernel, stride, [(padding, padding)], matmul_dtype)
    out_len = (x.shape[1] + 2 * padding - k) // stride + 1
    out_dtype = x.dtype
    if matmul_dtype is not None:  # Round before the windows: they copy x K times.
        x, kernel = x.astype(matmul_dtype), kernel.astype(matmul_dtype)
    patches = _windows(x, [j - padding for j in range(k)], out_len, stride)  # [B, L', K*C]
    return _matmul(patches, kernel.reshape(k * c, o), matmul_dtype).astype(out_dtype)


def _phase_taps(k: int, stride: int, padding: int) -> list[list[tuple[int, int]]]:
    """Per output phase r, the (input offset d, kernel tap) pairs with y[qs+r] += x[q+d] W[tap].

    From y[i·s − p + tap] += x[i] W[tap]: output o = q·s + r reads i = q + (r + p − tap)/s for
    every tap ≡ r + p (mod s). E.g. K 4, s 2, p 1: y[2q] = x[q] W1 + x[q−1] W3 and
    y[2q+1] = x[q+1] W0 + x[q] W2.
    """
    return [
        [((r + padding - tap) // stride, tap) for tap in range((r + padding) % stride, k, stride)]
        for r in range(stride)
    ]


def conv_transpose1d(
    x: jax.Array,
    kernel: jax.Array,
    stride: int,
    padding: int,
    impl: str,
    matmul_dtype: Any = None,
) -> jax.Array:
    """Transposed conv with PyTorch ConvTranspose1d semantics: y[i·s − p + k] += x[i] @ W[k].

    x: [B, L, C], kernel: [K, C, O] -> [B, (L − 1)·s − 2p + K, O]. `matmul_dtype` as in
    `conv1d`, on every path.
    """
    k, c, o = kernel.shape
    batch, length, _ = x.shape
    out_len = (length - 1) * stride - 2 * padding + k
    if impl in ("lax", "dilate"):
        # Equivalent direct conv: dilate x by s, pad K−1−p each side, flipped kernel.
        flipped, pad = kernel[::-1], k - 1 - padding
        if impl == "lax":
            return _lax_conv(x, flipped, 1, [(pad, pad)], matmul_dtype, lhs_dilation=(stride,))
        dilated = jnp.zeros((batch, (length - 1) * stride + 1, c), x.dtype)
        dilated = dilated.at[:, ::stride].set(x)
        return conv1d(dilated, flipped, 1, pad, "im2col", matmul_dtype)
    # Phases: one matmul per kernel tap on a shifted view of x, no zero-inserted or fused
    # weights (each tap's weights are read once, which is what batch-1 sampling is bound by).
    phases = _phase_taps(k, stride, padding)
    n_out = -(-out_len // stride)  # ceil: output positions per phase
    offsets = [d for taps in phases for d, _ in taps]
    left, right = max(0, -min(offsets)), max(0, n_out + max(offsets) - length)
    out_dtype = x.dtype
    if matmul_dtype is not None:
        x, kernel = x.astype(matmul_dtype), kernel.astype(matmul_dtype)
    xp = jnp.pad(x, ((0, 0), (left, right), (0, 0)))
    ys = [
        sum(
            _matmul(
                lax.slice_in_dim(xp, d + left, d + left + n_out, axis=1), kernel[tap], matmul_dtype
            )
            for d, tap in taps
        )
        if taps
        else jnp.zeros((batch, n_out, o), out_dtype)
        for taps in phases  # Static structure, unrolled at trace time.
    ]  # s x [B, n_out, O]
    y = jnp.stack(ys, axis=2).reshape(batch, n_out * stride, o)
    return y[:, :out_len].astype(out_dtype)


class Conv1d(nn.Module):
    """1-D conv, channels-last. [B, L, C] -> [B, (L + 2p − K)//stride + 1, features].

    padding None means K//2 ('same' for odd K at stride 1). Kernel [K, C, features].
    """

    features: int
    kernel_size: int = 5
    stride: int = 1
    padding: int | None = None
    impl: str = DEFAULT_CONV_IMPL
    dtype: Any = jnp.float32
    matmul_dtype: Any = None  # None: the conv in `dtype`; bfloat16: bf16 operands, f32 sums.

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.impl not in CONV_IMPLS:
            raise ValueError(f"Conv1d impl {self.impl!r}; expected one of {CONV_IMPLS}.")
        fan_in = self.kernel_size * x.shape[-1]
        shape = (self.kernel_size, x.shape[-1], self.features)
        kernel = self.param("kernel", _torch_uniform(fan_in), shape)
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        pad = self.kernel_size // 2 if self.padding is None else self.padding
        x, kernel, bias = (a.astype(self.dtype) for a in (x, kernel, bias))
        return conv1d(x, kernel, self.stride, pad, self.impl, self.matmul_dtype) + bias


class ConvTranspose1d(nn.Module):
    """Transposed 1-D conv (torch semantics). [B, L, C] -> [B, (L−1)·s − 2p + K, features].

    Defaults are Diffuser's Upsample1d (K 4, stride 2, padding 1: length doubles).
    """

    features: int
    kernel_size: int = 4
    stride: int = 2
    padding: int = 1
    impl: str = DEFAULT_UPSAMPLE_IMPL
    dtype: Any = jnp.float32
    matmul_dtype: Any = None  # as Conv1d.matmul_dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.impl not in UPSAMPLE_IMPLS:
            raise ValueError(
                f"ConvTranspose1d impl {self.impl!r}; expected one of {UPSAMPLE_IMPLS}."
            )
        fan_in = self.kernel_size * x.shape[-1]
        shape = (self.kernel_size, x.shape[-1], self.features)
        kernel = self.param("kernel", _torch_uniform(fan_in), shape)
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        x, kernel, bias = (a.astype(self.dtype) for a in (x, kernel, bias))
        y = conv_transpose1d(x, kernel, self.stride, self.padding, self.impl, self.matmul_dtype)
        return y + bias


def _dense(features: int, fan_in: int, dtype: Any, name: str | None = None) -> nn.Dense:
    init = _torch_uniform(fan_in)
    return nn.Dense(features, dtype=dtype, kernel_init=init, bias_init=init, name=name)


def _check_call(x, t, cond, cond_mask, horizon: int, transition_dim: int, cond_dim: int) -> None:
    """Raises ValueError unless a denoiser's inputs have the shapes its config expects."""
    if x.ndim != 3 or x.shape[1:] != (horizon, transition_dim):
        raise ValueError(f"x has shape {x.shape}; expected [batch, {horizon}, {transition_dim}].")
    batch = x.shape[0]
    if t.shape != (batch,):
        raise ValueError(f"t has shape {t.shape}; expected ({batch},).")
    if cond is not None:
        if cond_dim == 0:
            raise ValueError("cond was given but the network has cond_dim=0.")
        if cond.shape != (batch, cond_dim):
            raise ValueError(f"cond has shape {cond.shape}; expected ({batch}, {cond_dim}).")
    if cond_mask is not None and cond_mask.shape != (batch,):
        raise ValueError(f"cond_mask has shape {cond_mask.shape}; expected ({batch},).")


def _embedding(t, cond, cond_mask, dim: int, cond_dim: int, dt) -> jax.Array:
    """Time (and condition) embedding of the denoisers, created in the calling module.

    sinusoidal(t, dim) -> Dense(4·dim) -> Mish -> Dense(dim); with cond_dim > 0 also
    cond -> Dense(dim) -> Mish -> Dense(4·dim) -> Mish -> Dense(dim), times cond_mask,
    concatenated. t: [B] -> [B, dim] or [B, 2·dim]. cond None means fully dropped.
    """
    emb = sinusoidal_embedding(t, dim)
    emb = _dense(dim, 4 * dim, dt, "time_1")(mish(_dense(4 * dim, dim, dt, "time_0")(emb)))
    if cond_dim > 0:
        batch = t.shape[0]
        if cond is None:
            cond = jnp.zeros((batch, cond_dim), dt)
            cond_mask = jnp.zeros((batch,), dt)
        c = mish(_dense(dim, cond_dim, dt, "cond_0")(cond.astype(dt)))
        c = mish(_dense(4 * dim, dim, dt, "cond_1")(c))
        c = _dense(dim, 4 * dim, dt, "cond_2")(c)
        if cond_mask is not None:
            c = c * cond_mask.astype(c.dtype)[:, None]
        emb = jnp.concatenate([emb, c], axis=-1)  # [B, 2·dim]
    return emb


class Conv1dBlock(nn.Module):
    """Conv1d (K, 'same') -> GroupNorm(8) -> Mish. [B, L, C] -> [B, L, features]."""

    features: int
    kernel_size: int = 5
    impl: str = DEFAULT_CONV_IMPL
    dtype: Any = jnp.float32
    matmul_dtype: Any = None  # as Conv1d.matmul_dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        conv = dict(impl=self.impl, dtype=self.dtype, matmul_dtype=self.matmul_dtype)
        x = Conv1d(self.features, self.kernel_size, **conv)(x)
        x = nn.GroupNorm(num_groups=8, epsilon=1e-5, dtype=self.dtype)(x)
        return mish(x)


class ResidualTemporalBlock(nn.Module):
    """Two Conv1dBlocks, Dense(Mish(emb)) added between them, 1x1-conv residual if C changes.

    x: [B, L, C], emb: [B, E] -> [B, L, features].
    """

    features: int
    kernel_size: int = 5
    impl: str = DEFAULT_CONV_IMPL
    dtype: Any = jnp.float32
    matmul_dtype: Any = None  # as Conv1d.matmul_dtype

    @nn.compact
    def __call__(self, x: jax.Array, emb: jax.Array) -> jax.Array:
        conv = dict(impl=self.impl, dtype=self.dtype, matmul_dtype=self.matmul_dtype)
        cfg = dict(kernel_size=self.kernel_size, **conv)
        h = Conv1dBlock(self.features, **cfg)(x)
        h = h + _dense(self.features, emb.shape[-1], self.dtype)(mish(emb))[:, None, :]
        h = Conv1dBlock(self.features, **cfg)(h)
        if x.shape[-1] != self.features:
            x = Conv1d(self.features, 1, **conv, name="residual")(x)
        return h + x.astype(h.dtype)


class TemporalUnet(nn.Module):
    """Diffuser's temporal U-Net with Decision Diffuser's optional condition embedding.

    Embedding: sinusoidal(t, dim) -> Dense(4·dim) -> Mish -> Dense(dim); with cond_dim > 0 also
    cond -> Dense(dim) -> Mish -> Dense(4·dim) -> Mish -> Dense(dim), times cond_mask,
    concatenated (width 2·dim). Channels per level dim·m for m in dim_mults; each down level
    has two ResidualTemporalBlocks then a stride-2 conv (K 3) except the last; two mid
    blocks; each up level concatenates the skip, two blocks, a transposed conv (K 4, s 2).
    As in the reference, the first level's skip is not used. Output head Conv1dBlock(dim) ->
    1x1 conv to transition_dim. Returns x0 or ε (the caller decides the meaning).
    conv_impl / upsample_impl pick the execution path only (same params, same outputs);
    matmul_dtype=bfloat16 rounds the convs' operands (same params, outputs within ~1e-3).
    """

    horizon: int
    transition_dim: int
    dim: int = 32
    dim_mults: tuple[int, ...] = (1, 2, 4, 8)
    cond_dim: int = 0
    kernel_size: int = 5
    dtype: Any = jnp.float32
    conv_impl: str = DEFAULT_CONV_IMPL
    upsample_impl: str = DEFAULT_UPSAMPLE_IMPL
    matmul_dtype: Any = None  # None: convs in `dtype`; bfloat16: bf16 operands, f32 sums.

    def _check_config(self) -> None:
        if not self.dim_mults or any(m <= 0 for m in self.dim_mults):
            raise ValueError(f"dim_mults {self.dim_mults} must be non-empty positive integers.")
        check_horizon(self.horizon, self.dim_mults)
        if self.dim <= 0 or self.dim % 8:
            raise ValueError(f"dim {self.dim} must be a positive multiple of 8 (GroupNorm(8)).")
        if self.transition_dim <= 0 or self.cond_dim < 0:
            raise ValueError(
                f"transition_dim {self.transition_dim} must be > 0 and cond_dim "
                f"{self.cond_dim} >= 0."
            )
        if self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size {self.kernel_size} must be odd ('same' padding).")

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        t: jax.Array,
        cond: jax.Array | None = None,
        cond_mask: jax.Array | None = None,
    ) -> jax.Array:
        """x: [B, H, D], t: [B] int, cond: [B, cond_dim] | None, cond_mask: [B] -> [B, H, D].

        cond_mask 1 keeps the condition, 0 drops it (classifier-free guidance); cond None with
        cond_dim > 0 means fully dropped. Guidance: stack cond and uncond rows in one batch.
        """
        self._check_config()
        _check_call(x, t, cond, cond_mask, self.horizon, self.transition_dim, self.cond_dim)
        dim, dt = self.dim, self.dtype
        emb = _embedding(t, cond, cond_mask, dim, self.cond_dim, dt)

        md = self.matmul_dtype
        block = dict(kernel_size=self.kernel_size, impl=self.conv_impl, dtype=dt, matmul_dtype=md)
        conv = dict(impl=self.conv_impl, dtype=dt, matmul_dtype=md)
        chans = [dim * m for m in self.dim_mults]
        last = len(chans) - 1
        h = x.astype(dt)  # [B, H, D]
        skips = []
        for i, ch in enumerate(chans):  # Static network structure, unrolled at trace time.
            h = ResidualTemporalBlock(ch, **block, name=f"down_{i}_0")(h, emb)
            h = ResidualTemporalBlock(ch, **block, name=f"down_{i}_1")(h, emb)
            skips.append(h)  # [B, H / 2**i, ch]
            if i < last:
                h = Conv1d(ch, 3, 2, 1, **conv, name=f"down_{i}_pool")(h)
        h = ResidualTemporalBlock(chans[-1], **block, name="mid_0")(h, emb)
        h = ResidualTemporalBlock(chans[-1], **block, name="mid_1")(h, emb)
        for i in range(last, 0, -1):
            h = jnp.concatenate([h, skips[i]], axis=-1)  # [B, H / 2**i, 2·chans[i]]
            h = ResidualTemporalBlock(chans[i - 1], **block, name=f"up_{i}_0")(h, emb)
            h = ResidualTemporalBlock(chans[i - 1], **block, name=f"up_{i}_1")(h, emb)
            up = ConvTranspose1d(
                chans[i - 1], impl=self.upsample_impl, dtype=dt, matmul_dtype=md, name=f"up_{i}_up"
            )
            h = up(h)  # [B, H / 2**(i-1), chans[i-1]]
        h = Conv1dBlock(dim, **block, name="final_block")(h)
        out = Conv1d(self.transition_dim, 1, **conv, name="final_conv")(h)
        return out.astype(x.dtype)  # [B, H, D]


class TrajectoryMLP(nn.Module):
    """A residual MLP denoiser over the whole flattened plan (same call as `TemporalUnet`).

    For short horizons on CPUs a few wide matmuls beat a U-Net of convolutions over a
    sequence of length 16-32 (BUILD_NOTES.md, "CPU recipe"). Layout: x [B, H, D] is flattened
    to [B, H·D] and concatenated with the time (and condition) embedding of `TemporalUnet`
    (sinusoidal(t, dim) -> Dense(4·dim) -> Mish -> Dense(dim); condition MLP × cond_mask);
    Dense(width); `depth` pre-norm residual blocks h + Dense(Mish(Dense(LayerNorm(h) +
    Dense(emb)))); LayerNorm -> Dense(H·D) -> [B, H, D]. Returns x0 or ε.
    """

    horizon: int
    transition_dim: int
    dim: int = 32  # width of the time / condition embeddings.
    width: int = 512  # hidden width of the residual blocks.
    depth: int = 3  # number of residual blocks.
    cond_dim: int = 0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        t: jax.Array,
        cond: jax.Array | None = None,
        cond_mask: jax.Array | None = None,
    ) -> jax.Array:
        """x: [B, H, D], t: [B] int, cond: [B, cond_dim] | None, cond_mask: [B] -> [B, H, D]."""
        if self.width <= 0 or self.depth < 0 or self.dim <= 1:
            raise ValueError(
                f"TrajectoryMLP needs width > 0, depth >= 0, dim > 1; got width={self.width}, "
                f"depth={self.depth}, dim={self.dim}."
            )
        _check_call(x, t, cond, cond_mask, self.horizon, self.transition_dim, self.cond_dim)
        dt = self.dtype
        emb = _embedding(t, cond, cond_mask, self.dim, self.cond_dim, dt)  # [B, E]
        batch = x.shape[0]
        flat = x.astype(dt).reshape(batch, -1)  # [B, H·D]
        h = jnp.concatenate([flat, emb], axis=-1)
        h = _dense(self.width, h.shape[-1], dt, "in")(h)  # [B, width]
        for i in range(self.depth):  # Static structure, unrolled at trace time.
            z = nn.LayerNorm(dtype=dt, name=f"block_{i}_norm")(h)
            z = z + _dense(self.width, emb.shape[-1], dt, f"block_{i}_emb")(mish(emb))
            z = mish(_dense(self.width, self.width, dt, f"block_{i}_0")(z))
            h = h + _dense(self.width, self.width, dt, f"block_{i}_1")(z)
        h = nn.LayerNorm(dtype=dt, name="out_norm")(h)
        out = _dense(flat.shape[-1], self.width, dt, "out")(h)
        return out.reshape(x.shape).astype(x.dtype)  # [B, H, D]


class InverseDynamics(nn.Module):
    """Decision Diffuser's inverse model: MLP(s_t ⊕ s_next) with ReLU -> a.

    s_t, s_next: [B, obs_dim] -> [B, action_dim]. num_layers hidden layers of hidden_dim.
    """

    action_dim: int
    hidden_dim: int = 256
    num_layers: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, s_t: jax.Array, s_next: jax.Array) -> jax.Array:
        if s_t.ndim != 2 or s_t.shape != s_next.shape:
            raise ValueError(
                f"s_t {s_t.shape} and s_next {s_next.shape} must both be [batch, obs_dim]."
            )
        h = jnp.concatenate([s_t, s_next], axis=-1).astype(self.dtype)  # [B, 2·obs_dim]
        for i in range(self.num_layers):
            h = nn.relu(_dense(self.hidden_dim, h.shape[-1], self.dtype, f"hidden_{i}")(h))
        out = _dense(self.action_dim, h.shape[-1], self.dtype, "out")(h)
        return out.astype(s_t.dtype)
