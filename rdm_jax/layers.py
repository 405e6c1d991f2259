"""Network layers: Mish, PyTorch-style init, the sinusoidal step embedding and 1-D convs.

Layout is channels-last throughout: every 1-D convolution maps
`[batch, length, in_channels] -> [batch, length', features]`.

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
trained with one path runs with another. `matmul_dtype=jnp.bfloat16` rounds each conv's
operands to bfloat16 and accumulates in float32, so only the convolutions change precision;
on CPUs with AVX512_BF16 that makes batched forwards ~1.45x faster (docs/performance.md).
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
    return _rounded_dot_general(a, b, (((a.ndim - 1,), (0,)), ((), ())), matmul_dtype)


def _rounded_dot_general(a, b, dimension_numbers, matmul_dtype: Any, precision=None) -> jax.Array:
    """`lax.dot_general` of a and b rounded to `matmul_dtype`, the products summed in f32."""
    return lax.dot_general(
        a.astype(matmul_dtype),
        b.astype(matmul_dtype),
        dimension_numbers,
        precision=precision,
        preferred_element_type=jnp.float32,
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


def _dense(
    features: int, fan_in: int, dtype: Any, name: str | None = None, matmul_dtype: Any = None
) -> nn.Dense:
    """`nn.Dense` [..., fan_in] -> [..., features] with PyTorch's init.

    `matmul_dtype` (e.g. bfloat16): the matmul's operands are rounded to it and summed in
    float32 (`_RoundedDot`); the parameters, the bias add and the output stay in `dtype`.
    """
    init = _torch_uniform(fan_in)
    kw = {} if matmul_dtype is None else dict(dot_general=_RoundedDot(matmul_dtype))
    return nn.Dense(features, dtype=dtype, kernel_init=init, bias_init=init, name=name, **kw)


class _RoundedDot:
    """A `dot_general` for `nn.Dense` whose operands are rounded to `matmul_dtype` and whose
    products are summed in float32 (a hashable callable, as Module attributes must be)."""

    def __init__(self, matmul_dtype: Any):
        self.matmul_dtype = jnp.dtype(matmul_dtype)

    def __call__(self, lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        del preferred_element_type  # Always a float32 sum.
        return _rounded_dot_general(lhs, rhs, dimension_numbers, self.matmul_dtype, precision)

    def __eq__(self, other):
        return isinstance(other, _RoundedDot) and other.matmul_dtype == self.matmul_dtype

    def __hash__(self):
        return hash((_RoundedDot, self.matmul_dtype))
