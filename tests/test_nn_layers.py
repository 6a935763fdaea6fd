"""Layers vs PyTorch (float64), both convolution implementations, init bounds, jit == no-jit."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from secd_jax.nn import layers as L

RNG = np.random.default_rng(0)

# Jitted once per static configuration: eager dispatch compiles every primitive separately, which is
# slow on a 2-core machine.
_conv1d = jax.jit(L.conv1d, static_argnames=("stride", "padding", "dilation", "impl"))
_conv_t1d = jax.jit(L.conv_transpose1d, static_argnames=("stride", "padding", "output_padding", "impl"))
_conv2d = jax.jit(L.conv2d, static_argnames=("stride", "padding"))
_pool = jax.jit(L.max_pool2d, static_argnames=("kernel_size", "stride", "padding"))
_group_norm = jax.jit(L.group_norm, static_argnames=("num_groups", "eps", "out_dtype"))
_mish_and_grad = jax.jit(lambda x: (L.mish(x), jax.vmap(jax.grad(L.mish))(x)))


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x))


@pytest.mark.parametrize("impl", L.CONV_IMPLS)
@pytest.mark.parametrize("k,stride,padding,dilation", [(5, 1, 2, 1), (3, 2, 1, 1), (1, 1, 0, 1), (3, 1, 2, 2), (4, 3, 0, 1)])
def test_conv1d_matches_torch(x64, impl, k, stride, padding, dilation):
    x = RNG.standard_normal((2, 11, 3))
    w = RNG.standard_normal((4, 3, k))  # torch [out, in, k]
    b = RNG.standard_normal(4)
    ref = F.conv1d(_t(x.transpose(0, 2, 1)), _t(w), _t(b), stride=stride, padding=padding, dilation=dilation)
    p = {"w": jnp.asarray(w.transpose(2, 1, 0)), "b": jnp.asarray(b)}
    y = _conv1d(p, jnp.asarray(x), stride=stride, padding=padding, dilation=dilation, impl=impl)
    assert y.shape[1] == L.conv1d_out_length(11, k, stride, padding, dilation)
    np.testing.assert_allclose(np.asarray(y), ref.numpy().transpose(0, 2, 1), atol=1e-12)


@pytest.mark.parametrize("impl", L.CONV_IMPLS)
@pytest.mark.parametrize("k,stride,padding,out_pad", [(4, 2, 1, 0), (3, 2, 1, 1), (5, 3, 2, 0), (1, 1, 0, 0), (2, 2, 0, 0), (7, 2, 3, 1)])
def test_conv_transpose1d_matches_torch(x64, impl, k, stride, padding, out_pad):
    x = RNG.standard_normal((2, 6, 3))
    w = RNG.standard_normal((3, 5, k))  # torch [in, out, k]
    b = RNG.standard_normal(5)
    ref = F.conv_transpose1d(_t(x.transpose(0, 2, 1)), _t(w), _t(b), stride=stride, padding=padding,
                             output_padding=out_pad)
    p = {"w": jnp.asarray(w.transpose(2, 0, 1)), "b": jnp.asarray(b)}
    y = _conv_t1d(p, jnp.asarray(x), stride=stride, padding=padding, output_padding=out_pad, impl=impl)
    assert y.shape[1] == L.conv_transpose1d_out_length(6, k, stride, padding, out_pad)
    np.testing.assert_allclose(np.asarray(y), ref.numpy().transpose(0, 2, 1), atol=1e-12)


def test_conv2d_and_max_pool_match_torch(x64):
    x = RNG.standard_normal((2, 9, 10, 3))
    w = RNG.standard_normal((4, 3, 3, 3))
    ref = F.conv2d(_t(x.transpose(0, 3, 1, 2)), _t(w), stride=2, padding=1)
    y = _conv2d({"w": jnp.asarray(w.transpose(2, 3, 1, 0))}, jnp.asarray(x), stride=2, padding=1)
    np.testing.assert_allclose(np.asarray(y), ref.numpy().transpose(0, 2, 3, 1), atol=1e-12)
    ref_pool = F.max_pool2d(_t(x.transpose(0, 3, 1, 2)), 3, 2, 1)
    np.testing.assert_array_equal(np.asarray(_pool(jnp.asarray(x), kernel_size=3, stride=2, padding=1)),
                                  ref_pool.numpy().transpose(0, 2, 3, 1))


@pytest.mark.parametrize("shape,groups", [((3, 7, 16), 8), ((2, 5, 6, 12), 3), ((2, 4, 8), 1)])
def test_group_norm_matches_torch(x64, shape, groups):
    x = RNG.standard_normal(shape) * 3.0 + 1.5
    c = shape[-1]
    gamma, beta = RNG.standard_normal(c), RNG.standard_normal(c)
    perm = (0, x.ndim - 1) + tuple(range(1, x.ndim - 1))
    ref = F.group_norm(_t(x.transpose(perm)), groups, _t(gamma), _t(beta), eps=1e-5).numpy()
    y = _group_norm({"scale": jnp.asarray(gamma), "bias": jnp.asarray(beta)}, jnp.asarray(x), groups)
    np.testing.assert_allclose(np.asarray(y), ref.transpose(np.argsort(perm)), atol=1e-12)


def test_group_norm_bf16_input_uses_float32_statistics():
    x = jnp.asarray(RNG.standard_normal((2, 8, 16)) * 0.1 + 4.0, jnp.bfloat16)
    p = L.init_group_norm(16)
    y32 = _group_norm(p, x, 8, out_dtype=jnp.float32)
    ref = _group_norm(p, x.astype(jnp.float32), 8)
    assert y32.dtype == jnp.float32 and jax.eval_shape(lambda v: L.group_norm(p, v, 8), x).dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(y32), np.asarray(ref), atol=1e-5)


def test_group_norm_rejects_indivisible_channels():
    with pytest.raises(ValueError, match="divisible by num_groups"):
        L.group_norm(L.init_group_norm(6), jnp.zeros((1, 2, 6)), 4)


def test_mish_matches_reference(x64):
    x = np.concatenate([np.linspace(-60, 60, 2001), [-1e3, 1e3, 0.0, 19.999, 20.0, 20.001]])
    ref = torch.nn.functional.mish(_t(x)).numpy()
    y, g = _mish_and_grad(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-13, atol=1e-300)
    assert np.all(np.isfinite(np.asarray(g)))


def test_mish_float32_and_gradient():
    x = jnp.linspace(-30, 30, 601, dtype=jnp.float32)
    ref_fn = lambda v: v * jnp.tanh(jax.nn.softplus(v))  # noqa: E731
    y, g = _mish_and_grad(x)
    ref, g_ref = jax.jit(lambda v: (ref_fn(v), jax.vmap(jax.grad(ref_fn))(v)))(x)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=2e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-5, atol=1e-6)


def test_sinusoidal_embedding_layout(x64):
    t = jnp.asarray([0.0, 7.0, 99.0])
    emb = np.asarray(L.sinusoidal_embedding(t, 256, dtype=jnp.float64))
    f = np.exp(-np.arange(128) * math.log(10000) / 127)
    np.testing.assert_allclose(emb[:, :128], np.sin(np.asarray(t)[:, None] * f), atol=1e-13)
    np.testing.assert_allclose(emb[:, 128:], np.cos(np.asarray(t)[:, None] * f), atol=1e-13)
    assert emb.shape == (3, 256) and emb[0, 0] == 0.0 and emb[0, 128] == 1.0
    with pytest.raises(ValueError, match="even"):
        L.sinusoidal_embedding(t, 7)


def test_linear_matches_torch(x64):
    x, w, b = RNG.standard_normal((3, 2, 5)), RNG.standard_normal((4, 5)), RNG.standard_normal(4)
    ref = F.linear(_t(x), _t(w), _t(b)).numpy()
    np.testing.assert_allclose(np.asarray(L.linear({"w": jnp.asarray(w.T), "b": jnp.asarray(b)}, jnp.asarray(x))), ref,
                               atol=1e-12)


# name -> (init, fan_in PyTorch uses for the bound)
_INITS = {
    "linear": (lambda k: L.init_linear(k, 64, 8), 64),
    "conv1d": (lambda k: L.init_conv1d(k, 16, 8, 5), 80),
    "conv_transpose1d": (lambda k: L.init_conv_transpose1d(k, 64, 4, 4), 16),  # out * k, not in * k
    "conv2d": (lambda k: L.init_conv2d(k, 3, 8, 7), 147),
}


def test_init_uses_pytorch_default_bounds():
    params = jax.jit(lambda k: {n: f(jax.random.fold_in(k, i)) for i, (n, (f, _)) in enumerate(_INITS.items())})(
        jax.random.key(1))
    for name, (_, fan_in) in _INITS.items():
        bound = 1.0 / math.sqrt(fan_in)
        for leaf in (params[name]["w"], params[name]["b"]):
            a = np.asarray(leaf)
            assert a.dtype == np.float32
            assert np.abs(a).max() <= bound, name
            if a.size >= 256:  # a uniform sample of this size reaches 90% of its bound
                assert np.abs(a).max() > 0.9 * bound, name
    gn = L.init_group_norm(6)
    np.testing.assert_array_equal(np.asarray(gn["scale"]), np.ones(6))
    np.testing.assert_array_equal(np.asarray(gn["bias"]), np.zeros(6))


def test_init_shapes_are_channels_last():
    shapes = jax.eval_shape(lambda k: {
        "linear": L.init_linear(k, 5, 3), "conv1d": L.init_conv1d(k, 5, 3, 7),
        "convT": L.init_conv_transpose1d(k, 5, 3, 4), "conv2d": L.init_conv2d(k, 5, 3, 3, bias=False)},
        jax.random.key(0))
    assert shapes["linear"]["w"].shape == (5, 3)
    assert shapes["conv1d"]["w"].shape == (7, 5, 3)
    assert shapes["convT"]["w"].shape == (4, 5, 3)
    assert shapes["conv2d"].keys() == {"w"} and shapes["conv2d"]["w"].shape == (3, 3, 5, 3)
    assert L.count_params(shapes["conv1d"]) == 5 * 3 * 7 + 3


def _layer_stack(p, x):
    h = L.mish(L.group_norm(p["n"], L.conv1d(p["c"], x, padding=2), 4))
    return L.conv_transpose1d(p["t"], h, stride=2, padding=1)


def test_layers_jit_equals_nojit():
    p = {"c": {"w": jnp.asarray(RNG.standard_normal((5, 3, 8)), jnp.float32), "b": jnp.ones(8)},
         "n": L.init_group_norm(8), "t": {"w": jnp.asarray(RNG.standard_normal((4, 8, 8)), jnp.float32)}}
    x = jnp.asarray(RNG.standard_normal((2, 8, 3)), jnp.float32)
    y = _layer_stack(p, x)
    assert y.shape == (2, 16, 8)
    np.testing.assert_allclose(np.asarray(jax.jit(_layer_stack)(p, x)), np.asarray(y), rtol=1e-5, atol=1e-6)
