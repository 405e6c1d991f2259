"""Denoiser networks: the Diffuser / Decision-Diffuser temporal U-Net and inverse dynamics.

Layout is channels-last throughout: a trajectory batch is `[batch, horizon, transition_dim]`.
The layers (Mish, PyTorch-style init, the step embedding and the 1-D convolutions with their
interchangeable execution paths) are in `rdm_jax.layers`. `conv_impl` / `upsample_impl` pick
a conv path only (same parameters, same outputs); `matmul_dtype=jnp.bfloat16` rounds each
conv's operands to bfloat16 and accumulates in float32, so only the convolutions change
precision (norms, Mish, embeddings and outputs stay in `dtype`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax.layers import (
    DEFAULT_CONV_IMPL,
    DEFAULT_UPSAMPLE_IMPL,
    Conv1d,
    ConvTranspose1d,
    _dense,
    mish,
    sinusoidal_embedding,
)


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
    # Operand dtype of the input, residual-block and output matmuls (e.g. jnp.bfloat16:
    # operands rounded to it, sums in float32; the embeddings, norms and adds stay float32);
    # None: float32 throughout.
    matmul_dtype: Any = None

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
        md = self.matmul_dtype
        h = _dense(self.width, h.shape[-1], dt, "in", md)(h)  # [B, width]
        for i in range(self.depth):  # Static structure, unrolled at trace time.
            z = nn.LayerNorm(dtype=dt, name=f"block_{i}_norm")(h)
            z = z + _dense(self.width, emb.shape[-1], dt, f"block_{i}_emb")(mish(emb))
            z = mish(_dense(self.width, self.width, dt, f"block_{i}_0", md)(z))
            h = h + _dense(self.width, self.width, dt, f"block_{i}_1", md)(z)
        h = nn.LayerNorm(dtype=dt, name="out_norm")(h)
        out = _dense(flat.shape[-1], self.width, dt, "out", md)(h)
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
