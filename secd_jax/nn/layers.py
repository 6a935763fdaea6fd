"""Hand-written layers with PyTorch semantics and PyTorch default initialisation.

Layout: channels last. 1D activations are [B, T, C] (NWC), 2D activations [B, H, W, C] (NHWC); XLA's
GPU convolutions and matrix products prefer channels last, so no transposes are needed anywhere.

Every layer is a pair `init_<layer>(key, ...) -> params` (a dict of arrays only, so it is a plain pytree
for grad / optimisers / checkpoints) and `<layer>(params, x, ...)`; `<layer>_spec(...)` gives the same tree
with ParamSpec leaves (shape + initialiser), so a whole network is initialised by `materialize` from one
random draw taking the static hyper-parameters
(stride, padding, groups) as arguments. Weights are cast to the dtype of `x`: the caller chooses the
compute dtype by casting the activations (see `unet.apply(..., compute_dtype=...)`).

Weight layouts (ours vs PyTorch):
- Linear          w [in, out]            (PyTorch [out, in])
- Conv1d          w [k, in, out]  "WIO"  (PyTorch [out, in, k])
- ConvTranspose1d w [k, in, out]         (PyTorch [in, out, k]); `in` = channels of the input x
- Conv2d          w [kh, kw, in, out] "HWIO" (PyTorch [out, in, kh, kw])
- GroupNorm       scale [C], bias [C]    (PyTorch weight [C], bias [C])

Initialisation follows PyTorch's defaults: weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)) with
fan_in = in * prod(kernel) (ConvTranspose: out * kernel, because PyTorch reads fan_in from dim 1 of its
[in, out, k] weight); GroupNorm scale 1, bias 0.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

Array = Any
Params = dict

CONV_IMPLS = ("xla", "im2col")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Shape and initialiser of one parameter; a pytree leaf of a network's spec tree.

    init: 'uniform' = U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (PyTorch's Linear/Conv default), 'ones', 'zeros'.
    """

    shape: tuple[int, ...]
    init: str = "uniform"
    fan_in: int = 1


def materialize(key: Array, specs: Any, *, dtype: Any = jnp.float32) -> Any:
    """Arrays for a pytree of ParamSpec leaves, from ONE random draw sliced per leaf.

    A single draw instead of one per leaf keeps XLA:CPU compile time of a whole network's init to about a
    second (dozens of separate threefry calls take tens of seconds to compile on 2 cores).
    """
    leaves, treedef = jax.tree_util.tree_flatten(specs)
    n_uniform = sum(math.prod(s.shape) for s in leaves if s.init == "uniform")
    u = jax.random.uniform(key, (n_uniform,), dtype, -1.0, 1.0) if n_uniform else None
    out, offset = [], 0
    for s in leaves:
        if s.init == "uniform":
            n = math.prod(s.shape)
            out.append(u[offset: offset + n].reshape(s.shape) * jnp.asarray(1.0 / math.sqrt(s.fan_in), dtype))
            offset += n
        elif s.init == "ones":
            out.append(jnp.ones(s.shape, dtype))
        elif s.init == "zeros":
            out.append(jnp.zeros(s.shape, dtype))
        else:
            raise ValueError(f"ParamSpec.init must be 'uniform', 'ones' or 'zeros'; got {s.init!r}")
    return jax.tree_util.tree_unflatten(treedef, out)


def spec_shapes(specs: Any, dtype: Any = jnp.float32) -> Any:
    """jax.ShapeDtypeStruct leaves for a spec tree (nothing is computed)."""
    return jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, jnp.dtype(dtype)), specs)


def _stat_dtype(dtype: Any) -> Any:
    """Dtype for reductions and the fused elementwise tail: at least float32 (float64 stays float64)."""
    return jnp.promote_types(dtype, jnp.float32)


# --------------------------------------------------------------------------------------------- linear
def linear_spec(in_features: int, out_features: int, *, bias: bool = True) -> dict:
    """nn.Linear(in_features, out_features): {'w': [in, out], 'b': [out]}, fan_in = in."""
    p = {"w": ParamSpec((in_features, out_features), "uniform", in_features)}
    if bias:
        p["b"] = ParamSpec((out_features,), "uniform", in_features)
    return p


def init_linear(key: Array, in_features: int, out_features: int, *, bias: bool = True, dtype: Any = jnp.float32) -> Params:
    return materialize(key, linear_spec(in_features, out_features, bias=bias), dtype=dtype)


def linear(params: Params, x: Array) -> Array:
    """x [..., in] -> [..., out]."""
    y = x @ params["w"].astype(x.dtype)
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y


# --------------------------------------------------------------------------------------------- conv1d
def conv1d_spec(in_channels: int, out_channels: int, kernel_size: int, *, bias: bool = True) -> dict:
    """nn.Conv1d(in, out, k): {'w': [k, in, out], 'b': [out]}, fan_in = in * k."""
    fan_in = in_channels * kernel_size
    p = {"w": ParamSpec((kernel_size, in_channels, out_channels), "uniform", fan_in)}
    if bias:
        p["b"] = ParamSpec((out_channels,), "uniform", fan_in)
    return p


def init_conv1d(key: Array, in_channels: int, out_channels: int, kernel_size: int, *, bias: bool = True,
                dtype: Any = jnp.float32) -> Params:
    return materialize(key, conv1d_spec(in_channels, out_channels, kernel_size, bias=bias), dtype=dtype)


def conv1d_out_length(length: int, kernel_size: int, stride: int = 1, padding: int = 0, dilation: int = 1) -> int:
    return (length + 2 * padding - dilation * (kernel_size - 1) - 1) // stride + 1


def _im2col_1d(x: Array, kernel_size: int, stride: int, dilation: int, out_len: int) -> Array:
    """x [B, T', C] (already padded) -> patches [B, out_len, k*C], tap-major (matches w.reshape(k*C, O))."""
    if kernel_size == 1 and stride == 1:
        return x[:, :out_len]
    span = stride * (out_len - 1) + 1
    cols = [x[:, j * dilation: j * dilation + span: stride] for j in range(kernel_size)]
    return jnp.concatenate(cols, axis=-1)


def conv1d(params: Params, x: Array, *, stride: int = 1, padding: int = 0, dilation: int = 1,
           impl: str = "xla") -> Array:
    """PyTorch Conv1d on NWC data: x [B, T, Cin] -> [B, T_out, Cout].

    impl 'xla': one lax.conv_general_dilated. impl 'im2col': the k shifted (strided) slices are
    concatenated along channels and multiplied with w reshaped to [k*Cin, Cout]: one matrix product,
    which XLA can fuse with the slicing (and with the elementwise producer of x) on GPU.
    """
    w = params["w"].astype(x.dtype)
    k, cin, cout = w.shape
    if impl == "xla":
        y = lax.conv_general_dilated(x, w, window_strides=(stride,), padding=[(padding, padding)],
                                     rhs_dilation=(dilation,), dimension_numbers=("NWC", "WIO", "NWC"))
    elif impl == "im2col":
        out_len = conv1d_out_length(x.shape[1], k, stride, padding, dilation)
        xp = jnp.pad(x, ((0, 0), (padding, padding), (0, 0))) if padding else x
        y = _im2col_1d(xp, k, stride, dilation, out_len) @ w.reshape(k * cin, cout)
    else:
        raise ValueError(f"impl must be one of {CONV_IMPLS}; got {impl!r}")
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y


# ----------------------------------------------------------------------------------- conv_transpose1d
def conv_transpose1d_spec(in_channels: int, out_channels: int, kernel_size: int, *, bias: bool = True) -> dict:
    """nn.ConvTranspose1d(in, out, k): {'w': [k, in, out], 'b': [out]}, fan_in = out * k (PyTorch's rule)."""
    fan_in = out_channels * kernel_size
    p = {"w": ParamSpec((kernel_size, in_channels, out_channels), "uniform", fan_in)}
    if bias:
        p["b"] = ParamSpec((out_channels,), "uniform", fan_in)
    return p


def init_conv_transpose1d(key: Array, in_channels: int, out_channels: int, kernel_size: int, *, bias: bool = True,
                          dtype: Any = jnp.float32) -> Params:
    return materialize(key, conv_transpose1d_spec(in_channels, out_channels, kernel_size, bias=bias), dtype=dtype)


def conv_transpose1d_out_length(length: int, kernel_size: int, stride: int = 1, padding: int = 0,
                                output_padding: int = 0) -> int:
    return (length - 1) * stride - 2 * padding + kernel_size + output_padding


def conv_transpose1d(params: Params, x: Array, *, stride: int = 1, padding: int = 0, output_padding: int = 0,
                     impl: str = "xla") -> Array:
    """PyTorch ConvTranspose1d on NWC data: x [B, T, Cin] -> [B, (T-1)s - 2p + k + output_padding, Cout].

    y[o] = sum_{i, j : o = i*s - p + j} x[i] w[j].
    impl 'xla': the equivalent forward convolution (input dilated by s, padded k-1-p on each side, kernel
    flipped along taps; our w is already [k, in, out] so no in/out swap is needed).
    impl 'im2col': polyphase form without the multiplications by inserted zeros. Write o + p = q*s + r
    (r the phase); then y[o] = sum_m x[q - m] w[r + s*m] for m < J = ceil(k/s). One matrix product of the
    J-tap patches [B, Q, J*Cin] with a combined weight [J*Cin, s*Cout] gives every phase at once; the
    reshape [B, Q, s*Cout] -> [B, Q*s, Cout] interleaves phases for free, then crop p.
    """
    w = params["w"].astype(x.dtype)
    k, cin, cout = w.shape
    t_in = x.shape[1]
    out_len = conv_transpose1d_out_length(t_in, k, stride, padding, output_padding)
    if impl == "xla":
        lo = k - 1 - padding
        y = lax.conv_general_dilated(x, w[::-1], window_strides=(1,), padding=[(lo, lo + output_padding)],
                                     lhs_dilation=(stride,), dimension_numbers=("NWC", "WIO", "NWC"))
    elif impl == "im2col":
        s = stride
        n_taps = -(-k // s)
        n_q = -(-(out_len + padding) // s)
        wp = jnp.pad(w, ((0, n_taps * s - k), (0, 0), (0, 0))) if n_taps * s != k else w
        # wp[m*s + r] -> [m, r]; patch element a holds x[q - (J-1) + a], i.e. m = J-1-a: flip m.
        wc = wp.reshape(n_taps, s, cin, cout)[::-1].transpose(0, 2, 1, 3).reshape(n_taps * cin, s * cout)
        xp = jnp.pad(x, ((0, 0), (n_taps - 1, max(0, n_q - t_in)), (0, 0)))
        z = _im2col_1d(xp, n_taps, 1, 1, n_q) @ wc
        y = z.reshape(z.shape[0], n_q * s, cout)[:, padding: padding + out_len]
    else:
        raise ValueError(f"impl must be one of {CONV_IMPLS}; got {impl!r}")
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y


# --------------------------------------------------------------------------------------------- conv2d
def conv2d_spec(in_channels: int, out_channels: int, kernel_size: int | tuple[int, int], *, bias: bool = True) -> dict:
    """nn.Conv2d(in, out, k): {'w': [kh, kw, in, out], 'b': [out]}, fan_in = in * kh * kw."""
    kh, kw = (kernel_size, kernel_size) if isinstance(kernel_size, int) else tuple(kernel_size)
    fan_in = in_channels * kh * kw
    p = {"w": ParamSpec((kh, kw, in_channels, out_channels), "uniform", fan_in)}
    if bias:
        p["b"] = ParamSpec((out_channels,), "uniform", fan_in)
    return p


def init_conv2d(key: Array, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int], *,
                bias: bool = True, dtype: Any = jnp.float32) -> Params:
    return materialize(key, conv2d_spec(in_channels, out_channels, kernel_size, bias=bias), dtype=dtype)


def conv2d(params: Params, x: Array, *, stride: int = 1, padding: int = 0) -> Array:
    """PyTorch Conv2d on NHWC data: x [B, H, W, Cin] -> [B, H', W', Cout]."""
    w = params["w"].astype(x.dtype)
    y = lax.conv_general_dilated(x, w, window_strides=(stride, stride), padding=[(padding, padding)] * 2,
                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y


def max_pool2d(x: Array, *, kernel_size: int, stride: int, padding: int = 0) -> Array:
    """PyTorch MaxPool2d on NHWC data (padding counts as -inf)."""
    init = jnp.array(-jnp.inf, x.dtype)
    return lax.reduce_window(x, init, lax.max, (1, kernel_size, kernel_size, 1), (1, stride, stride, 1),
                             ((0, 0), (padding, padding), (padding, padding), (0, 0)))


# ------------------------------------------------------------------------------------------ group norm
def group_norm_spec(num_channels: int) -> dict:
    """nn.GroupNorm(G, C): {'scale': ones [C], 'bias': zeros [C]}."""
    return {"scale": ParamSpec((num_channels,), "ones"), "bias": ParamSpec((num_channels,), "zeros")}


def init_group_norm(num_channels: int, *, dtype: Any = jnp.float32) -> Params:
    return materialize(None, group_norm_spec(num_channels), dtype=dtype)


def group_norm(params: Params, x: Array, num_groups: int, *, eps: float = 1e-5, out_dtype: Any = None) -> Array:
    """PyTorch GroupNorm on channels-last data: x [B, *spatial, C] -> same shape.

    Statistics are taken over the spatial axes and the C/G channels of each group, in at least float32
    (bfloat16 activations are upcast). Mean and E[x^2] are independent reductions of the same input, so
    XLA computes both in one pass; the normalisation then folds into a per-(sample, channel) affine map
    that fuses with whatever elementwise op follows (Mish, FiLM). `out_dtype` (default x.dtype) lets a
    caller keep the fused tail in float32.
    """
    c = x.shape[-1]
    if c % num_groups:
        raise ValueError(f"group_norm: channels {c} must be divisible by num_groups {num_groups}")
    sdt = _stat_dtype(x.dtype)
    xs = x.astype(sdt)
    g = xs.reshape(*x.shape[:-1], num_groups, c // num_groups)
    axes = tuple(range(1, x.ndim - 1)) + (x.ndim,)
    mean = jnp.mean(g, axis=axes, keepdims=True)
    var = jnp.maximum(jnp.mean(g * g, axis=axes, keepdims=True) - mean * mean, 0.0)
    inv = lax.rsqrt(var + eps)
    # Per-(sample, channel) affine: y = x * a + b with a = inv * scale, b = bias - mean * a.
    gc = (num_groups, c // num_groups)
    a_g = inv * params["scale"].astype(sdt).reshape(gc)          # [B, 1.., G, C/G]
    b_g = params["bias"].astype(sdt).reshape(gc) - mean * a_g
    bshape = (x.shape[0],) + (1,) * (x.ndim - 2) + (c,)
    a, b = a_g.reshape(bshape), b_g.reshape(bshape)
    y = xs * a + b
    return y.astype(x.dtype if out_dtype is None else out_dtype)


# ------------------------------------------------------------------------------------------ activations
def mish(x: Array) -> Array:
    """Mish(x) = x * tanh(softplus(x)), with one exp: tanh(log(1+n)) = n(n+2) / (n(n+2) + 2), n = e^x.

    Exact algebraically; for x > 20, tanh(softplus(x)) == 1 to float64 precision (1 - 2e^{-40}), and the
    exp argument is clipped there so it never overflows.
    """
    n = jnp.exp(jnp.minimum(x, 20.0))
    t = n * (n + 2.0)
    return jnp.where(x > 20.0, x, x * (t / (t + 2.0)))


def relu(x: Array) -> Array:
    return jnp.maximum(x, 0)


# ------------------------------------------------------------------------------------------ embedding
def sinusoidal_embedding(t: Array, dim: int, *, dtype: Any = jnp.float32) -> Array:
    """DP's SinusoidalPosEmb: t [B] -> [B, dim] = [sin(t f_j) for j < dim/2, cos(t f_j) for j < dim/2],
    f_j = exp(-j ln(10000) / (dim/2 - 1)). `dim` must be even and >= 4."""
    if dim % 2 or dim < 4:
        raise ValueError(f"sinusoidal_embedding: dim must be even and >= 4; got {dim}")
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=dtype) * (-math.log(10000.0) / (half - 1)))
    arg = jnp.asarray(t).astype(dtype)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def count_params(params: Any) -> int:
    """Number of scalars in a parameter pytree (works on jax.eval_shape output too)."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(params)))
