"""Diffusion Policy's ConditionalUnet1D (CNN variant, global conditioning), channels-last.

Architecture (Diffusion Policy's ConditionalUnet1D, CNN variant), for down_dims (d0, d1, ..., dn):
  cond = concat(step_encoder(t) [+ step_encoder2(t2)], global_cond)          [B, E + G]
  step_encoder = sinusoidal(E) -> Linear(E, 4E) -> Mish -> Linear(4E, E)
  down level l: Res(c_in, d_l), Res(d_l, d_l), push skip, Downsample (not on the last level)
  mid: Res(dn, dn) x 2
  up level (reverse of levels 1..n): concat(x, pop skip), Res(2 d_l, d_{l-1}), Res(d_{l-1}, d_{l-1}), Upsample
  final: Conv1dBlock(d0, d0, k) -> Conv1d(d0, Da, 1)
  Res(cin, cout): h = Conv1dBlock(x); [scale, shift] = Linear(Mish(cond)); h = scale*h + shift;
                  h = Conv1dBlock(h); out = h + (Conv1d_1x1(x) if cin != cout else x)
  Conv1dBlock = Conv1d(k, pad k//2) -> GroupNorm -> Mish.
DP quirk kept for parity: the final Conv1dBlock always uses 8 GroupNorm groups (DP does not pass
n_groups to it), whatever `n_groups` is.

Shapes: sample [B, T, Da] with T divisible by 2**(len(down_dims)-1); timestep [B] (or a scalar,
broadcast); global_cond [B, G]; output [B, T, Da]; features [B, T, d0].
Loading DP's PyTorch state_dict into this parameter tree (and back): `secd_jax.nn.torch_convert`.

Performance notes (measured in benchmarks/): everything is channels last, so the only reshapes are the free
ones of im2col / group norm. Each Conv1dBlock is conv -> (one two-output reduction for the group
statistics) -> one elementwise pass (normalise + Mish + FiLM, computed in float32, written in the compute
dtype). FiLM projections of all blocks depend only on `cond`, so they are computed before the trunk
(optionally as ONE matrix product over concatenated weights: `fuse_film`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import _validate as V
from secd_jax.nn import layers as L

Array = Any
Params = dict

FINAL_BLOCK_GROUPS = 8  # DP builds final_conv's Conv1dBlock with the default n_groups=8
COMPUTE_DTYPES = (None, "float32", "bfloat16", "float64")


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    """Config of ConditionalUnet1D. Field names 1-7 are DP's constructor arguments.

    input_dim: action dim Da (>= 1).
    global_cond_dim: G, size of the observation features (>= 0; None or 0 = no global condition).
    diffusion_step_embed_dim: E, index embedding size (even, >= 4).
    down_dims: channel widths per level (non-empty, each divisible by n_groups; d0 also by 8).
    kernel_size: odd, >= 1 (padding k//2 keeps the length).
    n_groups: GroupNorm groups (>= 1).
    cond_predict_scale: FiLM with scale and shift (True, DP's setting for these tasks) or shift only.
    second_index_embedding: add a second index embedding (same architecture as the first, own params,
      'step_encoder2') of `timestep2` to the first one (MP1's r, CTM's s). False = DP's exact tree.
    conv_impl: 'xla' (lax.conv_general_dilated) or 'im2col' (matrix products); same numbers.
    compute_dtype: None (= the parameters' dtype), 'float32', 'bfloat16' or 'float64'. Group statistics
      and the normalise/Mish/FiLM tail always run in >= float32; outputs come back in the params' dtype.
    fuse_film: compute all blocks' FiLM projections with one matrix product (same numbers).
    split_skip: in each up level, do not concatenate x with the skip map: the first residual block's
      k-tap conv and 1x1 residual conv apply the matching input-channel slices of their (unchanged)
      weights to x and to the skip separately and add the results (same function, same parameters;
      sums in a different order, so equal up to rounding). A speed switch (benchmarks/bench_policy.py).
    """

    input_dim: int
    global_cond_dim: int | None = None
    diffusion_step_embed_dim: int = 256
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    cond_predict_scale: bool = True
    second_index_embedding: bool = False
    conv_impl: str = "xla"
    compute_dtype: str | None = None
    fuse_film: bool = False
    split_skip: bool = False

    def __post_init__(self) -> None:
        V.check_int("UNetConfig.input_dim", self.input_dim, min_value=1)
        g = 0 if self.global_cond_dim is None else V.check_int("UNetConfig.global_cond_dim", self.global_cond_dim, min_value=0)
        object.__setattr__(self, "global_cond_dim", g)
        e = V.check_int("UNetConfig.diffusion_step_embed_dim", self.diffusion_step_embed_dim, min_value=4)
        if e % 2:
            raise ValueError(f"UNetConfig.diffusion_step_embed_dim must be even; got {e}")
        if isinstance(self.down_dims, (str, bytes)) or not hasattr(self.down_dims, "__len__") or len(self.down_dims) == 0:
            raise ValueError(f"UNetConfig.down_dims must be a non-empty sequence of ints; got {self.down_dims!r}")
        dims = tuple(V.check_int(f"UNetConfig.down_dims[{i}]", d, min_value=1) for i, d in enumerate(self.down_dims))
        object.__setattr__(self, "down_dims", dims)
        k = V.check_int("UNetConfig.kernel_size", self.kernel_size, min_value=1)
        if k % 2 == 0:
            raise ValueError(f"UNetConfig.kernel_size must be odd (padding k//2 keeps the length); got {k}")
        ng = V.check_int("UNetConfig.n_groups", self.n_groups, min_value=1)
        for i, d in enumerate(dims):
            if d % ng:
                raise ValueError(f"UNetConfig.down_dims[{i}] = {d} must be divisible by n_groups = {ng}")
        if dims[0] % FINAL_BLOCK_GROUPS:
            raise ValueError(f"UNetConfig.down_dims[0] = {dims[0]} must be divisible by {FINAL_BLOCK_GROUPS} "
                             "(DP's final Conv1dBlock always uses 8 groups)")
        for name in ("cond_predict_scale", "second_index_embedding", "fuse_film", "split_skip"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"UNetConfig.{name} must be a bool; got {getattr(self, name)!r}")
        if self.conv_impl not in L.CONV_IMPLS:
            raise ValueError(f"UNetConfig.conv_impl must be one of {L.CONV_IMPLS}; got {self.conv_impl!r}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"UNetConfig.compute_dtype must be one of {COMPUTE_DTYPES}; got {self.compute_dtype!r}")

    @property
    def cond_dim(self) -> int:
        """Size of the FiLM condition: index embedding first, then the global condition."""
        return self.diffusion_step_embed_dim + self.global_cond_dim

    @property
    def horizon_multiple(self) -> int:
        """The horizon T must be a multiple of this (one halving per down level but the last)."""
        return 2 ** (len(self.down_dims) - 1)


# ------------------------------------------------------------------------------------------ structure
def _res_specs(cfg: UNetConfig) -> list[tuple[tuple[str, ...], int, int]]:
    """(path, c_in, c_out) of every residual block, in execution order."""
    dims = (cfg.input_dim,) + cfg.down_dims
    in_out = list(zip(dims[:-1], dims[1:]))
    specs = []
    for l, (ci, co) in enumerate(in_out):
        specs += [(("down", f"level{l}", "res0"), ci, co), (("down", f"level{l}", "res1"), co, co)]
    mid = cfg.down_dims[-1]
    specs += [(("mid", "res0"), mid, mid), (("mid", "res1"), mid, mid)]
    for l, (ci, co) in enumerate(reversed(in_out[1:])):
        specs += [(("up", f"level{l}", "res0"), 2 * co, ci), (("up", f"level{l}", "res1"), ci, ci)]
    return specs


def _get(tree: Mapping, path: tuple[str, ...]) -> Any:
    for p in path:
        tree = tree[p]
    return tree


def _set(tree: dict, path: tuple[str, ...], value: Any) -> None:
    for p in path[:-1]:
        tree = tree.setdefault(p, {})
    tree[path[-1]] = value


# ------------------------------------------------------------------------------------------------ init
def _conv_block_spec(cin: int, cout: int, k: int) -> dict:
    return {"conv": L.conv1d_spec(cin, cout, k), "norm": L.group_norm_spec(cout)}


def _res_spec(cin: int, cout: int, cfg: UNetConfig) -> dict:
    film_out = 2 * cout if cfg.cond_predict_scale else cout
    p = {
        "conv0": _conv_block_spec(cin, cout, cfg.kernel_size),
        "conv1": _conv_block_spec(cout, cout, cfg.kernel_size),
        "film": L.linear_spec(cfg.cond_dim, film_out),
    }
    if cin != cout:
        p["residual"] = L.conv1d_spec(cin, cout, 1)
    return p


def _step_encoder_spec(e: int) -> dict:
    return {"linear0": L.linear_spec(e, 4 * e), "linear1": L.linear_spec(4 * e, e)}


def param_specs(cfg: UNetConfig) -> dict:
    """The parameter tree with layers.ParamSpec leaves (shape + PyTorch default initialiser).

    Tree: {'step_encoder': {'linear0', 'linear1'}, ['step_encoder2'],
           'down': {'level<l>': {'res0', 'res1', ['downsample']}}, 'mid': {'res0', 'res1'},
           'up': {'level<l>': {'res0', 'res1', 'upsample'}}, 'final': {'block', 'out'}};
    res block: {'conv0': {'conv', 'norm'}, 'conv1': {'conv', 'norm'}, 'film', ['residual']};
    conv/linear leaves 'w', 'b'; norm leaves 'scale', 'bias'.
    """
    if not isinstance(cfg, UNetConfig):
        raise ValueError(f"cfg must be a UNetConfig; got {type(cfg).__name__}")
    specs: dict = {"step_encoder": _step_encoder_spec(cfg.diffusion_step_embed_dim)}
    if cfg.second_index_embedding:
        specs["step_encoder2"] = _step_encoder_spec(cfg.diffusion_step_embed_dim)
    for path, ci, co in _res_specs(cfg):
        _set(specs, path, _res_spec(ci, co, cfg))
    for l, d in enumerate(cfg.down_dims[:-1]):
        _set(specs, ("down", f"level{l}", "downsample"), L.conv1d_spec(d, d, 3))
    for l, d in enumerate(reversed(cfg.down_dims[:-1])):
        _set(specs, ("up", f"level{l}", "upsample"), L.conv_transpose1d_spec(d, d, 4))
    d0 = cfg.down_dims[0]
    specs["final"] = {"block": _conv_block_spec(d0, d0, cfg.kernel_size), "out": L.conv1d_spec(d0, cfg.input_dim, 1)}
    return specs


def init(key: Array, cfg: UNetConfig, *, dtype: Any = jnp.float32) -> Params:
    """Parameters with PyTorch's default initialisation (tree: see param_specs)."""
    return L.materialize(key, param_specs(cfg), dtype=dtype)


def param_shapes(cfg: UNetConfig, *, dtype: Any = jnp.float32) -> Params:
    """The parameter tree as jax.ShapeDtypeStruct leaves (nothing is materialised)."""
    return L.spec_shapes(param_specs(cfg), dtype)


def param_count(cfg: UNetConfig) -> int:
    return L.count_params(param_shapes(cfg))


def add_second_index_embedding(key: Array, params: Params, cfg: UNetConfig, *, zero_init: bool = True
                               ) -> tuple[Params, UNetConfig]:
    """Warm start a two-index network (CTM's G(x, t, s), MP1's u(z, t, r)) from a one-index one.

    Returns (params with a fresh 'step_encoder2', cfg with second_index_embedding=True). With
    zero_init the last Linear of the new encoder is zero, so the new network initially computes exactly
    the old one for every timestep2.
    """
    if cfg.second_index_embedding or "step_encoder2" in params:
        raise ValueError("add_second_index_embedding: the network already has a second index embedding")
    dtype = params["final"]["block"]["conv"]["w"].dtype
    enc = L.materialize(key, _step_encoder_spec(cfg.diffusion_step_embed_dim), dtype=dtype)
    if zero_init:
        enc["linear1"] = jax.tree_util.tree_map(jnp.zeros_like, enc["linear1"])
    return {**params, "step_encoder2": enc}, dataclasses.replace(cfg, second_index_embedding=True)


# ----------------------------------------------------------------------------------------------- apply
def _resolve_dtype(params: Params, cfg: UNetConfig, compute_dtype: Any) -> tuple[Any, Any]:
    # Read the dtype from a block every variant keeps: SECD's heads replace params['final']['out'].
    pdt = jnp.dtype(params["final"]["block"]["conv"]["w"].dtype)
    cd = cfg.compute_dtype if compute_dtype is None else compute_dtype
    if cd is None:
        return pdt, pdt
    try:
        name = jnp.dtype(cd).name
    except TypeError:
        name = None
    if name is None or name not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype must be one of {COMPUTE_DTYPES}; got {cd!r}")
    return pdt, jnp.dtype(name)


def _check_inputs(cfg: UNetConfig, sample: Array, timestep: Array, global_cond: Array | None,
                  timestep2: Array | None) -> None:
    V.check_shape("sample", sample, (None, None, cfg.input_dim), "[B, T, Da]")
    b, t = np.shape(sample)[:2]
    if t < 1 or t % cfg.horizon_multiple:
        raise ValueError(f"sample horizon T = {t} must be a positive multiple of {cfg.horizon_multiple} "
                         f"(2**(len(down_dims)-1) for down_dims {cfg.down_dims})")
    for name, ts in (("timestep", timestep), ("timestep2", timestep2)):
        if ts is not None and np.ndim(ts) != 0:
            V.check_shape(name, ts, (b,), "[B] (or a scalar)")
    if cfg.global_cond_dim:
        if global_cond is None:
            raise ValueError(f"global_cond [B, {cfg.global_cond_dim}] is required (global_cond_dim = {cfg.global_cond_dim})")
        V.check_shape("global_cond", global_cond, (b, cfg.global_cond_dim), "[B, G]")
    elif global_cond is not None and np.shape(global_cond)[-1] != 0:
        raise ValueError("global_cond must be None: the config has global_cond_dim = 0")
    if cfg.second_index_embedding and timestep2 is None:
        raise ValueError("timestep2 [B] is required: the config has second_index_embedding = True")
    if not cfg.second_index_embedding and timestep2 is not None:
        raise ValueError("timestep2 was given but the config has second_index_embedding = False")
    for name, x in (("sample", sample), ("timestep", timestep), ("global_cond", global_cond), ("timestep2", timestep2)):
        V.check_finite(name, x)


def _step_embedding(p: Params, t: Array, batch: int, e: int, pdt: Any, cdt: Any) -> Array:
    """Index embedding [B, E]: the sinusoid in the params' precision (t up to ~100 needs float32 phase),
    the MLP in the compute dtype."""
    t = jnp.broadcast_to(jnp.asarray(t), (batch,))
    h = L.sinusoidal_embedding(t, e, dtype=L._stat_dtype(pdt)).astype(cdt)
    return L.linear(p["linear1"], L.mish(L.linear(p["linear0"], h)))


def _conv_parts(p: Params, xs: Array | tuple[Array, ...], *, padding: int = 0, impl: str) -> Array:
    """Conv1d of the channel concatenation of `xs` without building it: x [B, T, Cin] or a tuple of
    [B, T, C_i] with sum C_i = Cin -> [B, T, Cout]. Each part meets the input-channel slice of w that the
    concatenation would have met; the partial outputs are summed, then the bias is added once."""
    if not isinstance(xs, tuple):
        return L.conv1d(p, xs, padding=padding, impl=impl)
    y, start = None, 0
    for x in xs:
        c = x.shape[-1]
        part = L.conv1d({"w": p["w"][:, start:start + c]}, x, padding=padding, impl=impl)
        y = part if y is None else y + part
        start += c
    if start != p["w"].shape[1]:
        raise ValueError(f"_conv_parts: inputs have {start} channels in all, the weight expects {p['w'].shape[1]}")
    return y + p["b"].astype(y.dtype) if "b" in p else y


def _conv_block(p: Params, x: Array | tuple[Array, ...], *, k: int, groups: int, impl: str,
                film: tuple[Array, Array] | None = None, residual: Array | None = None) -> Array:
    """Conv1d(k, pad k//2) -> GroupNorm -> Mish [-> FiLM] [+ residual]: x [B, T, Cin] -> [B, T, Cout].

    x may be a tuple of maps whose channel concatenation is the input (see `_conv_parts`).
    The tail after the group statistics is one elementwise expression in >= float32, cast once at the end.
    """
    h = _conv_parts(p["conv"], x, padding=k // 2, impl=impl)
    out_dtype = (x[0] if isinstance(x, tuple) else x).dtype
    sdt = L._stat_dtype(h.dtype)
    y = L.mish(L.group_norm(p["norm"], h, groups, out_dtype=sdt))
    if film is not None:
        scale, shift = film
        y = y * scale[:, None, :] + shift[:, None, :] if scale is not None else y + shift[:, None, :]
    if residual is not None:
        y = y + residual.astype(sdt)
    return y.astype(out_dtype)


def _films(params: Params, cfg: UNetConfig, cond: Array, cdt: Any) -> dict[tuple[str, ...], tuple[Array | None, Array]]:
    """(scale, shift) [B, cout] (float32 or wider) for every residual block, from Mish(cond)."""
    specs = _res_specs(cfg)
    mc = L.mish(cond).astype(cdt)
    sdt = L._stat_dtype(cdt)
    if cfg.fuse_film:
        ws = [_get(params, path)["film"] for path, _, _ in specs]
        w = jnp.concatenate([f["w"] for f in ws], axis=1)
        b = jnp.concatenate([f["b"] for f in ws], axis=0)
        e_all = L.linear({"w": w, "b": b}, mc).astype(sdt)
        splits = np.cumsum([f["b"].shape[0] for f in ws])[:-1]
        embeds = jnp.split(e_all, splits, axis=-1)
    else:
        embeds = [L.linear(_get(params, path)["film"], mc).astype(sdt) for path, _, _ in specs]
    out = {}
    for (path, _, co), e in zip(specs, embeds):
        # DP: embed.reshape(B, 2, cout): the first cout entries are the scale, the next cout the shift.
        out[path] = (e[:, :co], e[:, co:]) if cfg.cond_predict_scale else (None, e)
    return out


def _res_block(p: Params, x: Array | tuple[Array, ...], film: tuple[Array | None, Array], cfg: UNetConfig,
               impl: str) -> Array:
    """x [B, T, Cin], or (x, skip) whose channel concatenation is the input (cfg.split_skip)."""
    k, g = cfg.kernel_size, cfg.n_groups
    h = _conv_block(p["conv0"], x, k=k, groups=g, impl=impl, film=film)
    if "residual" in p:
        res = _conv_parts(p["residual"], x, impl=impl)
    elif isinstance(x, tuple):
        res = jnp.concatenate(x, axis=-1)
    else:
        res = x
    return _conv_block(p["conv1"], h, k=k, groups=g, impl=impl, residual=res)


def apply_features(params: Params, cfg: UNetConfig, sample: Array, timestep: Array, global_cond: Array | None = None,
                   timestep2: Array | None = None, *, return_down: bool = False, compute_dtype: Any = None,
                   conv_impl: str | None = None) -> Array | tuple[Array, tuple[Array, ...]]:
    """Features entering the final 1x1 conv: [B, T, down_dims[0]] (what SECD's curve/clock heads read).

    sample [B, T, Da]; timestep [B] or scalar (int or float); global_cond [B, G] (None if G = 0);
    timestep2 [B] or scalar, only with cfg.second_index_embedding (its embedding is ADDED to timestep's).
    return_down: also return the down-level maps as pushed to the skip stack (after each level's second
    residual block, before downsampling): a tuple with entry l of shape [B, T / 2**l, down_dims[l]].
    compute_dtype / conv_impl: override the config's fields for this call.
    Outputs are in the parameters' dtype.
    """
    _check_inputs(cfg, sample, timestep, global_cond, timestep2)
    impl = cfg.conv_impl if conv_impl is None else conv_impl
    if impl not in L.CONV_IMPLS:
        raise ValueError(f"conv_impl must be one of {L.CONV_IMPLS}; got {impl!r}")
    pdt, cdt = _resolve_dtype(params, cfg, compute_dtype)
    b = sample.shape[0]
    e = cfg.diffusion_step_embed_dim

    emb = _step_embedding(params["step_encoder"], timestep, b, e, pdt, cdt)
    if cfg.second_index_embedding:
        emb = emb + _step_embedding(params["step_encoder2"], timestep2, b, e, pdt, cdt)
    cond = emb if not cfg.global_cond_dim else jnp.concatenate([emb, jnp.asarray(global_cond).astype(cdt)], axis=-1)
    films = _films(params, cfg, cond, cdt)

    x = jnp.asarray(sample).astype(cdt)
    skips = []
    n = len(cfg.down_dims)
    for l in range(n):
        lp = params["down"][f"level{l}"]
        x = _res_block(lp["res0"], x, films[("down", f"level{l}", "res0")], cfg, impl)
        x = _res_block(lp["res1"], x, films[("down", f"level{l}", "res1")], cfg, impl)
        skips.append(x)
        if l < n - 1:
            x = L.conv1d(lp["downsample"], x, stride=2, padding=1, impl=impl)
    for name in ("res0", "res1"):
        x = _res_block(params["mid"][name], x, films[("mid", name)], cfg, impl)
    down_maps = tuple(skips)
    for l in range(n - 1):
        lp = params["up"][f"level{l}"]
        x = (x, skips.pop()) if cfg.split_skip else jnp.concatenate([x, skips.pop()], axis=-1)
        x = _res_block(lp["res0"], x, films[("up", f"level{l}", "res0")], cfg, impl)
        x = _res_block(lp["res1"], x, films[("up", f"level{l}", "res1")], cfg, impl)
        x = L.conv_transpose1d(lp["upsample"], x, stride=2, padding=1, impl=impl)
    x = _conv_block(params["final"]["block"], x, k=cfg.kernel_size, groups=FINAL_BLOCK_GROUPS, impl=impl)
    feats = x.astype(pdt)
    if return_down:
        return feats, tuple(d.astype(pdt) for d in down_maps)
    return feats


def apply_head(params: Params, cfg: UNetConfig, features: Array, *, compute_dtype: Any = None,
               conv_impl: str | None = None) -> Array:
    """DP's final Conv1d(d0, Da, 1) on features [B, T, d0] -> [B, T, Da] (params' dtype)."""
    impl = cfg.conv_impl if conv_impl is None else conv_impl
    pdt, cdt = _resolve_dtype(params, cfg, compute_dtype)
    return L.conv1d(params["final"]["out"], features.astype(cdt), impl=impl).astype(pdt)


def apply(params: Params, cfg: UNetConfig, sample: Array, timestep: Array, global_cond: Array | None = None,
          timestep2: Array | None = None, *, compute_dtype: Any = None, conv_impl: str | None = None) -> Array:
    """DP's ConditionalUnet1D.forward: sample [B, T, Da], timestep [B], global_cond [B, G] -> [B, T, Da]."""
    feats = apply_features(params, cfg, sample, timestep, global_cond, timestep2,
                           compute_dtype=compute_dtype, conv_impl=conv_impl)
    return apply_head(params, cfg, feats, compute_dtype=compute_dtype, conv_impl=conv_impl)
