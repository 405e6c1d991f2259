"""Tests for rdm_jax.layers and networks: conv implementations, the U-Net, inverse dynamics."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdm_jax import layers, networks
from rdm_jax.networks import InverseDynamics, TemporalUnet, param_count

pytestmark = pytest.mark.slow  # compiles planners / MJX envs; out of the fast lane

TOL = dict(rtol=1e-5, atol=1e-5)


def _normal(seed, shape):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def _transpose_conv_by_definition(x, w, stride, padding):
    """PyTorch ConvTranspose1d, literally: y[i·s − p + k] += x[i] @ w[k], cropped to [0, L_out)."""
    batch, length, _ = x.shape
    k_size, _, c_out = w.shape
    out_len = (length - 1) * stride - 2 * padding + k_size
    y = np.zeros((batch, out_len, c_out), np.float64)
    for i in range(length):
        for k in range(k_size):
            o = i * stride - padding + k
            if 0 <= o < out_len:
                y[:, o] += x[:, i].astype(np.float64) @ w[k].astype(np.float64)
    return y


# ---------------------------------------------------------------- activation


def test_mish_is_x_tanh_softplus_with_its_gradient():
    # The one-exp form against the textbook x·tanh(log1p(eˣ)) in float64, across the
    # clamp at 20 and out to where eˣ would overflow float32.
    x = np.concatenate([np.linspace(-60.0, 60.0, 24001), [-1e4, -88.0, 0.0, 19.99, 20.01, 1e4]])
    x64 = x.astype(np.float64)
    sp = np.logaddexp(0.0, x64)
    want = x64 * np.tanh(sp)
    got = np.asarray(jax.jit(layers.mish)(jnp.asarray(x, jnp.float32)), np.float64)
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-7)
    # d/dx = tanh(sp) + x · sech²(sp) · sigmoid(x).
    sig = 0.5 * (1.0 + np.tanh(0.5 * x64))
    dwant = np.tanh(sp) + x64 * (1.0 - np.tanh(sp) ** 2) * sig
    dgot = jax.jit(jax.vmap(jax.grad(layers.mish)))(jnp.asarray(x, jnp.float32))
    assert np.all(np.isfinite(np.asarray(dgot)))
    np.testing.assert_allclose(np.asarray(dgot, np.float64), dwant, rtol=1e-5, atol=1e-6)
    # bfloat16 stays finite and close.
    xb = jnp.asarray(x, jnp.bfloat16)
    gb = np.asarray(layers.mish(xb), np.float64)
    assert layers.mish(xb).dtype == jnp.bfloat16
    np.testing.assert_allclose(gb, want, rtol=2e-2, atol=2e-2)


# ---------------------------------------------------------------- convolutions


@pytest.mark.parametrize(
    "batch,length,c_in,c_out,k,stride,pad",
    [
        (2, 8, 3, 5, 5, 1, 2),  # 'same' kernel 5
        (1, 4, 16, 16, 5, 1, 2),  # the short-sequence shape that is slow with nn.Conv
        (3, 16, 4, 6, 3, 2, 1),  # Diffuser's downsample: K 3, stride 2, padding 1
        (2, 9, 3, 2, 3, 2, 1),  # odd length, stride 2
        (2, 6, 4, 3, 1, 1, 0),  # 1x1 residual conv
    ],
)
def test_conv1d_impls_match_nn_conv(batch, length, c_in, c_out, k, stride, pad):
    x, w = _normal(0, (batch, length, c_in)), _normal(1, (k, c_in, c_out))
    ref = nn.Conv(c_out, (k,), strides=(stride,), padding=((pad, pad),), use_bias=False)
    expected = ref.apply({"params": {"kernel": w}}, x)
    for impl in layers.CONV_IMPLS:
        got = layers.conv1d(jnp.asarray(x), jnp.asarray(w), stride, pad, impl)
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, **TOL)


def test_conv1d_module_matches_nn_conv_with_same_params():
    x = _normal(2, (2, 10, 4))
    mod = layers.Conv1d(7, kernel_size=3, stride=2, padding=1)
    params = mod.init(jax.random.key(0), x)
    ref = nn.Conv(7, (3,), strides=(2,), padding=((1, 1),))
    np.testing.assert_allclose(mod.apply(params, x), ref.apply(params, x), **TOL)
    lax_mod = layers.Conv1d(7, kernel_size=3, stride=2, padding=1, impl="lax")
    np.testing.assert_allclose(lax_mod.apply(params, x), ref.apply(params, x), **TOL)


@pytest.mark.parametrize(
    "batch,length,c_in,c_out,k,stride,pad",
    [
        (2, 8, 3, 5, 4, 2, 1),  # Diffuser's upsample: length doubles
        (1, 4, 8, 8, 4, 2, 1),
        (1, 5, 4, 6, 3, 2, 1),  # odd output length 2L - 1
        (2, 7, 3, 4, 5, 3, 0),  # stride 3, no padding
        (2, 5, 3, 4, 2, 3, 0),  # kernel shorter than stride: one phase has no taps
    ],
)
def test_conv_transpose_impls_match_definition_and_nn_conv_transpose(
    batch, length, c_in, c_out, k, stride, pad
):
    x, w = _normal(3, (batch, length, c_in)), _normal(4, (k, c_in, c_out))
    expected = _transpose_conv_by_definition(x, w, stride, pad)
    # flax's ConvTranspose (transpose_kernel=False) convolves the s-dilated input with the kernel
    # as given; torch's transposed conv is that with the kernel flipped and padding K−1−p.
    flax_ref = nn.ConvTranspose(
        c_out, (k,), strides=(stride,), padding=((k - 1 - pad, k - 1 - pad),), use_bias=False
    )
    flax_out = flax_ref.apply({"params": {"kernel": w[::-1]}}, x)
    np.testing.assert_allclose(flax_out, expected, **TOL)
    for impl in layers.UPSAMPLE_IMPLS:
        got = layers.conv_transpose1d(jnp.asarray(x), jnp.asarray(w), stride, pad, impl)
        assert got.shape == expected.shape, impl
        np.testing.assert_allclose(got, expected, **TOL)


def test_auto_avoids_lax_conv_for_inputs_shorter_than_the_kernel():
    def uses_lax_conv(length, k):
        x, w = jnp.zeros((1, length, 8)), jnp.zeros((k, 8, 8))
        jaxpr = jax.make_jaxpr(lambda x, w: layers.conv1d(x, w, 1, k // 2, "auto"))(x, w)
        return "conv_general_dilated" in str(jaxpr)

    assert uses_lax_conv(8, 5) and uses_lax_conv(5, 5)
    assert not uses_lax_conv(4, 5) and not uses_lax_conv(8, 1)


def test_unknown_impls_raise():
    x = jnp.zeros((1, 4, 8))
    with pytest.raises(ValueError, match=r"'fft'.*expected one of"):
        layers.Conv1d(8, impl="fft").init(jax.random.key(0), x)
    with pytest.raises(ValueError, match=r"'nearest'.*expected one of"):
        layers.ConvTranspose1d(8, impl="nearest").init(jax.random.key(0), x)


# ---------------------------------------------------------------- temporal U-Net

TINY = dict(horizon=8, transition_dim=3, dim=8, dim_mults=(1, 2), cond_dim=1)


def _filled_params(model, *args):
    """Params of the right shapes without compiling init (threefry per leaf is slow to compile):
    seeded normal values, 0.2 scale, so a forward is well defined and finite."""
    shapes = jax.eval_shape(model.init, jax.random.key(0), *args)
    leaves, treedef = jax.tree_util.tree_flatten(shapes)
    rng = np.random.default_rng(11)
    filled = [0.2 * rng.normal(size=leaf.shape).astype(np.float32) for leaf in leaves]
    return jax.tree_util.tree_unflatten(treedef, filled)


@pytest.fixture(scope="module")
def tiny():
    """A tiny conditional U-Net (two levels), params, a jitted apply and a batch of inputs."""
    model = TemporalUnet(**TINY)
    x = jnp.asarray(_normal(5, (4, 8, 3)))  # [B, H, D]
    t = jnp.array([0, 3, 7, 19], jnp.int32)  # [B]
    cond = jnp.asarray(_normal(6, (4, 1)))  # [B, cond_dim]
    return model, _filled_params(model, x, t, cond), jax.jit(model.apply), x, t, cond


def _rtb_params(c_in, c_out, emb, k):
    """ResidualTemporalBlock: conv K (w+b), GN (scale+bias), Dense(emb), conv K, GN, 1x1 res."""
    count = k * c_in * c_out + c_out + 2 * c_out + emb * c_out + c_out
    count += k * c_out * c_out + c_out + 2 * c_out
    return count + (c_in * c_out + c_out if c_in != c_out else 0)


def _unet_params_by_hand(horizon, transition_dim, dim, dim_mults, cond_dim, k=5):
    """Parameter count derived from the architecture description (not from the code)."""
    del horizon  # Unused: convs are length-independent.
    count = (dim * 4 * dim + 4 * dim) + (4 * dim * dim + dim)  # time MLP dim -> 4dim -> dim
    emb = dim
    if cond_dim:
        count += (cond_dim * dim + dim) + (dim * 4 * dim + 4 * dim) + (4 * dim * dim + dim)
        emb = 2 * dim
    chans = [dim * m for m in dim_mults]
    c_prev = transition_dim
    for i, ch in enumerate(chans):  # down: two blocks, then a K-3 stride-2 conv but the last
        count += _rtb_params(c_prev, ch, emb, k) + _rtb_params(ch, ch, emb, k)
        count += 3 * ch * ch + ch if i < len(chans) - 1 else 0
        c_prev = ch
    count += 2 * _rtb_params(chans[-1], chans[-1], emb, k)  # mid
    for i in range(len(chans) - 1, 0, -1):  # up: concat skip, two blocks, K-4 transposed conv
        count += _rtb_params(2 * chans[i], chans[i - 1], emb, k)
        count += _rtb_params(chans[i - 1], chans[i - 1], emb, k)
        count += 4 * chans[i - 1] * chans[i - 1] + chans[i - 1]
    count += k * chans[0] * dim + dim + 2 * dim  # final Conv1dBlock(dim)
    return count + dim * transition_dim + transition_dim  # final 1x1 conv


@pytest.mark.parametrize(
    "cfg,batch",
    [
        (dict(horizon=8, transition_dim=3, dim=8, dim_mults=(1, 2), cond_dim=0), 2),
        (dict(horizon=16, transition_dim=5, dim=16, dim_mults=(1, 2, 4, 8), cond_dim=0), 1),
        (dict(horizon=100, transition_dim=4, dim=8, dim_mults=(1, 4, 8), cond_dim=1), 2),
        (dict(horizon=16, transition_dim=6, dim=8, dim_mults=(1,), cond_dim=3), 3),
    ],
)
def test_unet_output_shape_and_param_count(cfg, batch):
    model = TemporalUnet(**cfg)
    x = jnp.asarray(_normal(7, (batch, cfg["horizon"], cfg["transition_dim"])))
    t = jnp.zeros((batch,), jnp.int32)
    cond = jnp.ones((batch, cfg["cond_dim"])) if cfg["cond_dim"] else None
    params = _filled_params(model, x, t, cond)
    out = jax.jit(model.apply)(params, x, t, cond)
    assert out.shape == x.shape and out.dtype == x.dtype
    assert bool(jnp.all(jnp.isfinite(out)))
    assert param_count(params) == _unet_params_by_hand(**cfg)


def test_full_size_param_counts_match_derivation():
    """Diffuser-hopper and Decision-Diffuser-hopper sizes, shapes only (no compute)."""
    for cfg in (
        dict(horizon=32, transition_dim=14, dim=32, dim_mults=(1, 2, 4, 8), cond_dim=0),
        dict(horizon=100, transition_dim=11, dim=128, dim_mults=(1, 4, 8), cond_dim=1),
    ):
        x = jnp.zeros((1, cfg["horizon"], cfg["transition_dim"]))
        t = jnp.zeros((1,), jnp.int32)
        cond = jnp.zeros((1, 1)) if cfg["cond_dim"] else None
        shapes = jax.eval_shape(TemporalUnet(**cfg).init, jax.random.key(0), x, t, cond)
        assert param_count(shapes) == _unet_params_by_hand(**cfg)


def test_impls_give_the_same_network(tiny):
    """Same params, other conv paths (each path is checked layer by layer above)."""
    _, params, apply, x, t, cond = tiny
    expected = apply(params, x, t, cond)
    for conv_impl, up_impl in (("lax", "lax"), ("im2col", "dilate")):
        other = TemporalUnet(**TINY, conv_impl=conv_impl, upsample_impl=up_impl)
        np.testing.assert_allclose(jax.jit(other.apply)(params, x, t, cond), expected, **TOL)


def test_jit_equals_no_jit():
    """One level (no down/upsampling) keeps the op-by-op eager run cheap."""
    model = TemporalUnet(**dict(TINY, dim_mults=(1,)))
    x, t, cond = jnp.asarray(_normal(12, (2, 8, 3))), jnp.array([1, 5]), jnp.ones((2, 1))
    params = _filled_params(model, x, t, cond)
    np.testing.assert_allclose(
        model.apply(params, x, t, cond), jax.jit(model.apply)(params, x, t, cond), **TOL
    )


def test_init_is_keyed_and_torch_like():
    """The key alone decides the params (jit = op by op), another key others; kernels and
    biases in ±1/√fan_in, GroupNorm at (1, 0).

    One level keeps the init compile small (threefry per parameter leaf is slow to compile).
    """
    model = TemporalUnet(**dict(TINY, dim_mults=(1,)))
    x, t, cond = jnp.zeros((1, 8, 3)), jnp.zeros((1,), jnp.int32), jnp.zeros((1, 1))
    init = jax.jit(model.init)
    params = init(jax.random.key(0), x, t, cond)
    # Op by op (another program): the same parameters, so the key alone decides them.
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7),
        params,
        model.init(jax.random.key(0), x, t, cond),
    )
    other = init(jax.random.key(1), x, t, cond)
    leaves = zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(other), strict=True)
    assert any(not np.array_equal(a, b) for a, b in leaves)
    flat = {
        "/".join(k.key for k in path): v
        for path, v in jax.tree_util.tree_flatten_with_path(params["params"])[0]
    }
    conv = flat["down_0_0/Conv1dBlock_0/Conv1d_0/kernel"]  # [5, D=3, 8]: fan_in 15
    assert conv.shape == (5, 3, 8) and float(jnp.max(jnp.abs(conv))) <= 1 / np.sqrt(15)
    bias = flat["down_0_0/Conv1dBlock_0/Conv1d_0/bias"]
    assert float(jnp.max(jnp.abs(bias))) <= 1 / np.sqrt(15) and float(jnp.std(bias)) > 0
    dense = flat["time_0/kernel"]  # Dense(dim -> 4·dim): fan_in 8
    assert float(jnp.max(jnp.abs(dense))) <= 1 / np.sqrt(8)
    np.testing.assert_array_equal(flat["down_0_0/Conv1dBlock_0/GroupNorm_0/scale"], 1.0)
    np.testing.assert_array_equal(flat["down_0_0/Conv1dBlock_0/GroupNorm_0/bias"], 0.0)


def test_cond_mask_drops_the_condition(tiny):
    _, params, apply, x, t, cond = tiny
    zeros, ones = jnp.zeros((4,)), jnp.ones((4,))
    dropped = apply(params, x, t, cond, zeros)
    np.testing.assert_allclose(apply(params, x, t, cond + 5.0, zeros), dropped, **TOL)
    np.testing.assert_allclose(apply(params, x, t, None), dropped, **TOL)  # None = dropped
    kept = apply(params, x, t, cond, ones)
    np.testing.assert_allclose(apply(params, x, t, cond), kept, **TOL)  # default mask: keep
    assert float(jnp.max(jnp.abs(apply(params, x, t, cond + 5.0, ones) - kept))) > 1e-3
    assert float(jnp.max(jnp.abs(kept - dropped))) > 1e-3


def test_guidance_batch_rows_are_independent(tiny):
    """cond and uncond rows stacked in one batch give the same as two separate calls."""
    _, params, apply, x, t, cond = tiny
    mask = jnp.array([1.0, 0.0, 1.0, 0.0])
    stacked = apply(params, x, t, cond, mask)
    for i in range(4):
        one = apply(params, x[i : i + 1], t[i : i + 1], cond[i : i + 1], mask[i : i + 1])
        np.testing.assert_allclose(stacked[i : i + 1], one, **TOL)


def test_time_changes_the_output(tiny):
    _, params, apply, x, t, cond = tiny
    assert float(jnp.max(jnp.abs(apply(params, x, t + 1, cond) - apply(params, x, t, cond)))) > 1e-3
    # The step enters through the transformer sinusoidal embedding, sin(t ω_k) ⊕ cos(t ω_k)
    # with ω_k = 10000^(−k / (half − 1)), half = dim / 2 = 4: ω = 1, 10^(−4/3), 10^(−8/3), 1e-4.
    steps = np.array([0, 1, 7, 19])
    args = steps[:, None] * 10000.0 ** (-np.arange(4) / 3)
    want = np.concatenate([np.sin(args), np.cos(args)], axis=-1)
    got = layers.sinusoidal_embedding(jnp.asarray(steps), 8)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_array_equal(got[0], [0, 0, 0, 0, 1, 1, 1, 1])  # t = 0
    assert float(got[1, 0]) == pytest.approx(0.8414710, abs=1e-6)  # sin(1)


def test_gradient_is_finite_and_nonzero(tiny):
    model, params, _, x, t, cond = tiny

    def loss(p, x):
        return jnp.mean(model.apply(p, x, t, cond) ** 2)

    g_params, g_x = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, x)
    leaves = jax.tree_util.tree_leaves(g_params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0
    assert bool(jnp.all(jnp.isfinite(g_x))) and float(jnp.sum(jnp.abs(g_x))) > 0
    # The gradient's value: directional derivatives along random directions equal central
    # differences (L(θ + hv) − L(θ − hv)) / 2h of the loss (float32, h = 1e-2).
    f, h = jax.jit(loss), 1e-2
    v_x = jnp.asarray(_normal(13, x.shape))
    fd_x = (float(f(params, x + h * v_x)) - float(f(params, x - h * v_x))) / (2 * h)
    np.testing.assert_allclose(np.vdot(np.asarray(g_x, np.float64), v_x), fd_x, rtol=1e-2)
    rng = np.random.default_rng(14)
    v_p = jax.tree.map(lambda a: (0.1 * rng.normal(size=a.shape)).astype(np.float32), params)
    plus = jax.tree.map(lambda a, v: a + h * v, params, v_p)
    minus = jax.tree.map(lambda a, v: a - h * v, params, v_p)
    fd_p = (float(f(plus, x)) - float(f(minus, x))) / (2 * h)
    dot_p = sum(
        np.vdot(np.asarray(g, np.float64), v)
        for g, v in zip(leaves, jax.tree_util.tree_leaves(v_p), strict=True)
    )
    np.testing.assert_allclose(dot_p, fd_p, rtol=1e-2)


def test_bfloat16_compute_is_close_to_float32(tiny):
    _, params, apply, x, t, cond = tiny
    bf16 = TemporalUnet(**TINY, dtype=jnp.bfloat16)
    got = jax.jit(bf16.apply)(params, x, t, cond)
    assert got.dtype == jnp.float32  # output in the input's dtype
    expected = apply(params, x, t, cond)
    assert float(jnp.max(jnp.abs(got - expected))) < 0.1 * float(jnp.max(jnp.abs(expected)))


def test_check_horizon_message():
    networks.check_horizon(100, (1, 4, 8))  # 100 = 4 · 25
    with pytest.raises(ValueError, match=r"horizon 30 .* 8 .*nearest valid horizons: \[24, 32\]"):
        networks.check_horizon(30, (1, 2, 4, 8))
    with pytest.raises(ValueError, match=r"horizon 3 .*\[4\]"):
        networks.check_horizon(3, (1, 2, 4))


@pytest.mark.parametrize(
    "cfg,match",
    [
        (dict(TINY, horizon=10, dim_mults=(1, 2, 4)), "horizon 10 is not divisible by 4"),
        (dict(TINY, dim=12), "dim 12 must be a positive multiple of 8"),
        (dict(TINY, dim_mults=()), "dim_mults"),
        (dict(TINY, kernel_size=4), "kernel_size 4 must be odd"),
    ],
)
def test_bad_config_raises(cfg, match):
    x = jnp.zeros((1, cfg["horizon"], 3))
    with pytest.raises(ValueError, match=match):
        jax.eval_shape(TemporalUnet(**cfg).init, jax.random.key(0), x, jnp.zeros((1,), jnp.int32))


def test_bad_inputs_raise(tiny):
    model, params, _, x, t, cond = tiny
    cases = [
        (dict(x=x[:, :4]), r"x has shape \(4, 4, 3\); expected \[batch, 8, 3\]"),
        (dict(x=x[..., :2]), r"expected \[batch, 8, 3\]"),
        (dict(x=x[0]), r"x has shape \(8, 3\)"),
        (dict(t=t[:2]), r"t has shape \(2,\); expected \(4,\)"),
        (dict(t=t[:, None]), r"t has shape \(4, 1\)"),
        (dict(cond=cond[:, 0]), r"cond has shape \(4,\); expected \(4, 1\)"),
        (dict(cond_mask=jnp.ones((4, 1))), r"cond_mask has shape \(4, 1\); expected \(4,\)"),
    ]
    for override, match in cases:
        args = dict(dict(x=x, t=t, cond=cond, cond_mask=None), **override)
        with pytest.raises(ValueError, match=match):
            model.apply(params, **args)
    uncond = TemporalUnet(**dict(TINY, cond_dim=0))
    p0 = jax.eval_shape(uncond.init, jax.random.key(0), x, t)
    with pytest.raises(ValueError, match="cond was given but the network has cond_dim=0"):
        uncond.apply(p0, x, t, cond)


# ---------------------------------------------------------------- inverse dynamics


def test_inverse_dynamics_shapes_params_and_errors():
    obs, act, hidden = 5, 2, 16
    model = InverseDynamics(action_dim=act, hidden_dim=hidden, num_layers=2)
    s, s_next = jnp.asarray(_normal(8, (3, obs))), jnp.asarray(_normal(9, (3, obs)))
    params = model.init(jax.random.key(0), s, s_next)
    out = jax.jit(model.apply)(params, s, s_next)
    assert out.shape == (3, act)
    # Dense(2·obs -> h), Dense(h -> h), Dense(h -> act), each with bias.
    expected = (2 * obs * hidden + hidden) + (hidden * hidden + hidden) + (hidden * act + act)
    assert param_count(params) == expected
    np.testing.assert_allclose(model.apply(params, s, s_next), out, **TOL)
    # NumPy reference (float64): ReLU MLP of s_t ⊕ s_next with the same weights.
    w = jax.tree.map(lambda v: np.asarray(v, np.float64), params["params"])

    def reference(a, b):
        h = np.concatenate([np.asarray(a, np.float64), np.asarray(b, np.float64)], axis=-1)
        for i in range(2):
            h = np.maximum(h @ w[f"hidden_{i}"]["kernel"] + w[f"hidden_{i}"]["bias"], 0.0)
        return h @ w["out"]["kernel"] + w["out"]["bias"]

    np.testing.assert_allclose(out, reference(s, s_next), **TOL)
    swapped = model.apply(params, s_next, s)  # order matters: the MLP sees s_t ⊕ s_next
    np.testing.assert_allclose(swapped, reference(s_next, s), **TOL)
    assert float(jnp.max(jnp.abs(swapped - out))) > 1e-3
    with pytest.raises(ValueError, match=r"s_t \(3, 5\) and s_next \(3, 4\)"):
        model.apply(params, s, s_next[:, :4])


def test_param_count_sums_leaves():
    tree = {"a": jnp.zeros((2, 3)), "b": [jnp.zeros((4,)), jnp.zeros(())]}
    assert param_count(tree) == 2 * 3 + 4 + 1


# ------------------------------------------------------- bf16 conv operands (matmul_dtype)


def _bf16_rounded(a):
    return jnp.asarray(a, jnp.bfloat16).astype(jnp.float32)


def test_bf16_matmul_convs_are_f32_convs_of_rounded_operands():
    # Every path rounds x and the kernel to bf16 and sums in f32: the f32 conv of the
    # rounded operands, up to f32 summation order, and not the unrounded conv.
    x, w = _normal(7, (2, 8, 16)), _normal(8, (5, 16, 12))
    exact = layers.conv1d(jnp.asarray(x), jnp.asarray(w), 1, 2, "im2col")
    rounded = layers.conv1d(_bf16_rounded(x), _bf16_rounded(w), 1, 2, "im2col")
    for impl in layers.CONV_IMPLS:
        got = layers.conv1d(jnp.asarray(x), jnp.asarray(w), 1, 2, impl, jnp.bfloat16)
        assert got.dtype == jnp.float32, impl
        np.testing.assert_allclose(got, rounded, rtol=1e-5, atol=1e-5, err_msg=impl)
        assert float(jnp.max(jnp.abs(got - exact))) > 1e-3, impl  # the rounding happened
    wt = _normal(9, (4, 16, 12))
    exact_t = _transpose_conv_by_definition(x, wt, 2, 1)
    rounded_t = _transpose_conv_by_definition(
        np.asarray(_bf16_rounded(x)), np.asarray(_bf16_rounded(wt)), 2, 1
    )
    for impl in layers.UPSAMPLE_IMPLS:
        got = layers.conv_transpose1d(jnp.asarray(x), jnp.asarray(wt), 2, 1, impl, jnp.bfloat16)
        assert got.dtype == jnp.float32, impl
        np.testing.assert_allclose(got, rounded_t, rtol=1e-5, atol=1e-5, err_msg=impl)
        assert float(np.max(np.abs(np.asarray(got) - exact_t))) > 1e-3, impl


def test_bf16_matmul_unet_is_close_to_float32_with_the_same_params(tiny):
    _, params, apply, x, t, cond = tiny
    mixed = TemporalUnet(**TINY, matmul_dtype=jnp.bfloat16)
    mixed_apply = jax.jit(mixed.apply)
    got = mixed_apply(params, x, t, cond)
    expected = apply(params, x, t, cond)
    assert got.dtype == jnp.float32
    # Each row depends on its own inputs only: the batch reversed gives the rows reversed.
    flipped = mixed_apply(params, x[::-1], t[::-1], cond[::-1])
    np.testing.assert_allclose(flipped, got[::-1], rtol=1e-6, atol=1e-6)
    err = float(jnp.max(jnp.abs(got - expected)))
    assert 0 < err < 0.05 * float(jnp.max(jnp.abs(expected))), err


# ------------------------------------------------------- bf16 MLP operands (matmul_dtype)

MLP = dict(horizon=8, transition_dim=3, dim=8, width=32, depth=2, cond_dim=1)


def test_bf16_matmul_dense_is_the_f32_dense_of_rounded_operands():
    x, w, b = _normal(10, (4, 48)), _normal(11, (48, 24)), _normal(12, (24,))
    params = {"params": {"kernel": jnp.asarray(w), "bias": jnp.asarray(b)}}
    exact = layers._dense(24, 48, jnp.float32).apply(params, jnp.asarray(x))
    rounded = _bf16_rounded(x) @ _bf16_rounded(w) + b
    got = layers._dense(24, 48, jnp.float32, matmul_dtype=jnp.bfloat16).apply(
        params, jnp.asarray(x)
    )
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, rounded, rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(got - exact))) > 1e-3  # the rounding happened


def test_bf16_matmul_mlp_is_close_to_float32_with_the_same_params():
    x = jnp.asarray(_normal(13, (5, 8, 3)))
    t = jnp.array([0, 3, 7, 1, 19], jnp.int32)
    cond = jnp.asarray(_normal(14, (5, 1)))
    f32 = networks.TrajectoryMLP(**MLP)
    mixed = networks.TrajectoryMLP(**MLP, matmul_dtype=jnp.bfloat16)
    params = f32.init(jax.random.PRNGKey(0), x, t, cond)
    # The same parameters: bf16 is a run-time choice, not part of the weights.
    assert jax.tree.structure(params) == jax.tree.structure(
        mixed.init(jax.random.PRNGKey(0), x, t, cond)
    )
    got, expected = mixed.apply(params, x, t, cond), f32.apply(params, x, t, cond)
    assert got.dtype == jnp.float32
    flipped = mixed.apply(params, x[::-1], t[::-1], cond[::-1])
    np.testing.assert_allclose(flipped, got[::-1], rtol=1e-6, atol=1e-6)
    err = float(jnp.max(jnp.abs(got - expected)))
    assert 0 < err < 0.05 * float(jnp.max(jnp.abs(expected))), err
