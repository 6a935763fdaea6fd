"""Observation encoders E(o) -> global condition c [B, F] of the U-Net, behind one interface.

    cfg = EncoderConfig(low_dim=(("state", 20),))                  # DP low-dim convention
    params = init(key, cfg); c = apply(params, cfg, obs)           # obs [B, n_obs_steps, 20] -> [B, 40]
    feature_dim(cfg) == 40                                          # = U-Net global_cond_dim

Every observation step is encoded independently and the per-step features are flattened over steps
(DP's convention: G = n_obs_steps * per-step feature dim). Per step:
- low-dim keys: concatenated in config order, then an optional MLP (`mlp_dims`: Linear widths, Mish
  between layers, none after the last); with mlp_dims=() the normalised obs pass through unchanged (DP).
- image keys: one ResNet-18-style CNN per key (GroupNorm instead of BatchNorm, as DP does for its image
  policies), then spatial-softmax keypoints (robomimic's SpatialSoftmax) or global average pooling, then
  a Linear projection to `image_feature_dim`. Images are [B, n_obs, H, W, 3], uint8 (divided by 255) or
  float in [0, 1]; any H, W >= 32 works (84x84 sim, 224x224 robot).
Per-step features are [images in config order, low-dim], as DP's MultiImageObsEncoder orders them.

obs is a dict {key: array}; a bare array is accepted when the config has exactly one key. The encoder's
parameters are their own tree (the paper trains the image encoder at lr 1e-5, the generator at 1e-4).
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

POOLS = ("spatial_softmax", "avg")
MIN_IMAGE_SIZE = 32  # a ResNet-18 trunk downsamples by 32


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Observation encoder config.

    low_dim: ((key, dim), ...) low-dimensional inputs, each [B, n_obs_steps, dim] (already normalised).
    image_keys: (key, ...) RGB inputs, each [B, n_obs_steps, H, W, 3].
    n_obs_steps: observation history length (>= 1; 2 in the paper).
    mlp_dims: widths of the per-step state MLP on the concatenated low-dim inputs; () = identity.
    image_widths: channels of the 4 ResNet stages (64, 128, 256, 512 = ResNet-18); the stem has widths[0].
    image_blocks: BasicBlocks per stage (2 = ResNet-18).
    group_size: channels per GroupNorm group (DP: 16); must divide every width.
    pool: 'spatial_softmax' (num_keypoints (x, y) pairs) or 'avg' (global average pooling).
    num_keypoints: keypoints of the spatial softmax (robomimic: 32).
    image_feature_dim: per-image output of the projection Linear (DP / robomimic: 64).
    """

    low_dim: tuple[tuple[str, int], ...] = ()
    image_keys: tuple[str, ...] = ()
    n_obs_steps: int = 2
    mlp_dims: tuple[int, ...] = ()
    image_widths: tuple[int, ...] = (64, 128, 256, 512)
    image_blocks: int = 2
    group_size: int = 16
    pool: str = "spatial_softmax"
    num_keypoints: int = 32
    image_feature_dim: int = 64

    def __post_init__(self) -> None:
        low = tuple((k, d) for k, d in self.low_dim) if not isinstance(self.low_dim, (str, bytes)) else None
        if low is None:
            raise ValueError(f"EncoderConfig.low_dim must be a sequence of (key, dim) pairs; got {self.low_dim!r}")
        for k, d in low:
            if not isinstance(k, str) or not k:
                raise ValueError(f"EncoderConfig.low_dim keys must be non-empty strings; got {k!r}")
            V.check_int(f"EncoderConfig.low_dim[{k!r}]", d, min_value=1)
        object.__setattr__(self, "low_dim", tuple((k, int(d)) for k, d in low))
        if isinstance(self.image_keys, str):
            raise ValueError(f"EncoderConfig.image_keys must be a sequence of strings; got {self.image_keys!r}")
        imgs = tuple(self.image_keys)
        for k in imgs:
            if not isinstance(k, str) or not k:
                raise ValueError(f"EncoderConfig.image_keys must be non-empty strings; got {k!r}")
        object.__setattr__(self, "image_keys", imgs)
        names = [k for k, _ in self.low_dim] + list(imgs)
        if not names:
            raise ValueError("EncoderConfig needs at least one input: set low_dim and/or image_keys")
        if len(set(names)) != len(names):
            raise ValueError(f"EncoderConfig: observation keys must be unique; got {names}")
        V.check_int("EncoderConfig.n_obs_steps", self.n_obs_steps, min_value=1)
        mlp = tuple(V.check_int(f"EncoderConfig.mlp_dims[{i}]", d, min_value=1) for i, d in enumerate(self.mlp_dims))
        if mlp and not self.low_dim:
            raise ValueError("EncoderConfig.mlp_dims needs low_dim inputs to act on")
        object.__setattr__(self, "mlp_dims", mlp)
        widths = tuple(V.check_int(f"EncoderConfig.image_widths[{i}]", w, min_value=1)
                       for i, w in enumerate(self.image_widths))
        if len(widths) < 1:
            raise ValueError("EncoderConfig.image_widths must have at least one stage")
        object.__setattr__(self, "image_widths", widths)
        V.check_int("EncoderConfig.image_blocks", self.image_blocks, min_value=1)
        gs = V.check_int("EncoderConfig.group_size", self.group_size, min_value=1)
        for i, w in enumerate(widths):
            if w % gs:
                raise ValueError(f"EncoderConfig.image_widths[{i}] = {w} must be divisible by group_size = {gs}")
        if self.pool not in POOLS:
            raise ValueError(f"EncoderConfig.pool must be one of {POOLS}; got {self.pool!r}")
        V.check_int("EncoderConfig.num_keypoints", self.num_keypoints, min_value=1)
        V.check_int("EncoderConfig.image_feature_dim", self.image_feature_dim, min_value=1)

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.image_keys) + tuple(k for k, _ in self.low_dim)


def state_encoder_config(obs_dim: int, *, n_obs_steps: int = 2, mlp_dims: tuple[int, ...] = (),
                         key: str = "state") -> EncoderConfig:
    """The low-dim encoder on a single state vector (DP's convention when mlp_dims = ())."""
    return EncoderConfig(low_dim=((key, obs_dim),), n_obs_steps=n_obs_steps, mlp_dims=mlp_dims)


def step_feature_dim(cfg: EncoderConfig) -> int:
    """Per-observation-step feature size."""
    low = cfg.mlp_dims[-1] if cfg.mlp_dims else sum(d for _, d in cfg.low_dim)
    return len(cfg.image_keys) * cfg.image_feature_dim + (low if cfg.low_dim else 0)


def feature_dim(cfg: EncoderConfig) -> int:
    """F = n_obs_steps * per-step feature size: the U-Net's global_cond_dim."""
    return cfg.n_obs_steps * step_feature_dim(cfg)


# ------------------------------------------------------------------------------------------- ResNet
def _basic_block_spec(cin: int, cout: int, stride: int) -> dict:
    p = {"conv0": L.conv2d_spec(cin, cout, 3, bias=False), "norm0": L.group_norm_spec(cout),
         "conv1": L.conv2d_spec(cout, cout, 3, bias=False), "norm1": L.group_norm_spec(cout)}
    if stride != 1 or cin != cout:
        p["down_conv"] = L.conv2d_spec(cin, cout, 1, bias=False)
        p["down_norm"] = L.group_norm_spec(cout)
    return p


def _basic_block(p: Params, x: Array, stride: int, group_size: int) -> Array:
    """torchvision BasicBlock: conv3x3(s) -> GN -> ReLU -> conv3x3 -> GN, + shortcut, ReLU."""
    g = lambda c: c // group_size  # noqa: E731
    h = L.conv2d(p["conv0"], x, stride=stride, padding=1)
    h = L.relu(L.group_norm(p["norm0"], h, g(h.shape[-1])))
    h = L.conv2d(p["conv1"], h, padding=1)
    h = L.group_norm(p["norm1"], h, g(h.shape[-1]))
    if "down_conv" in p:
        s = L.conv2d(p["down_conv"], x, stride=stride)
        x = L.group_norm(p["down_norm"], s, g(s.shape[-1]))
    return L.relu(h + x)


def _stage_strides(cfg: EncoderConfig) -> list[int]:
    return [1] + [2] * (len(cfg.image_widths) - 1)


def _image_encoder_spec(cfg: EncoderConfig) -> dict:
    widths = cfg.image_widths
    p: dict = {"stem": {"conv": L.conv2d_spec(3, widths[0], 7, bias=False), "norm": L.group_norm_spec(widths[0])}}
    cin = widths[0]
    for s, (w, stride) in enumerate(zip(widths, _stage_strides(cfg))):
        for b in range(cfg.image_blocks):
            p.setdefault(f"stage{s}", {})[f"block{b}"] = _basic_block_spec(cin, w, stride if b == 0 else 1)
            cin = w
    if cfg.pool == "spatial_softmax":
        p["keypoints"] = L.conv2d_spec(cin, cfg.num_keypoints, 1)
        proj_in = 2 * cfg.num_keypoints
    else:
        proj_in = cin
    p["proj"] = L.linear_spec(proj_in, cfg.image_feature_dim)
    return p


def _spatial_softmax(x: Array) -> Array:
    """robomimic SpatialSoftmax (temperature 1): x [N, H, W, K] -> expected (x, y) in [-1, 1]^2 per
    keypoint, flattened [N, 2K] as (x_0, y_0, x_1, y_1, ...)."""
    n, h, w, k = x.shape
    att = jax.nn.softmax(x.reshape(n, h * w, k).astype(L._stat_dtype(x.dtype)), axis=1)
    pos_x, pos_y = jnp.meshgrid(jnp.linspace(-1.0, 1.0, w), jnp.linspace(-1.0, 1.0, h))  # [H, W] each
    ex = jnp.einsum("npk,p->nk", att, pos_x.reshape(-1).astype(att.dtype))
    ey = jnp.einsum("npk,p->nk", att, pos_y.reshape(-1).astype(att.dtype))
    return jnp.stack([ex, ey], axis=-1).reshape(n, 2 * k).astype(x.dtype)


def _image_encoder(p: Params, cfg: EncoderConfig, x: Array) -> Array:
    """x [N, H, W, 3] float -> [N, image_feature_dim]."""
    gs = cfg.group_size
    h = L.conv2d(p["stem"]["conv"], x, stride=2, padding=3)
    h = L.relu(L.group_norm(p["stem"]["norm"], h, h.shape[-1] // gs))
    h = L.max_pool2d(h, kernel_size=3, stride=2, padding=1)
    for s, stride in enumerate(_stage_strides(cfg)):
        for b in range(cfg.image_blocks):
            h = _basic_block(p[f"stage{s}"][f"block{b}"], h, stride if b == 0 else 1, gs)
    if cfg.pool == "spatial_softmax":
        feats = _spatial_softmax(L.conv2d(p["keypoints"], h))
    else:
        feats = jnp.mean(h.astype(L._stat_dtype(h.dtype)), axis=(1, 2)).astype(h.dtype)
    return L.linear(p["proj"], feats)


# ----------------------------------------------------------------------------------------- init/apply
def param_specs(cfg: EncoderConfig) -> dict:
    """{'images': {key: ResNet tree}} and/or {'mlp': {'layer<i>': Linear}}; {} for DP's plain state encoder.
    Leaves are layers.ParamSpec (shape + PyTorch default initialiser)."""
    if not isinstance(cfg, EncoderConfig):
        raise ValueError(f"cfg must be an EncoderConfig; got {type(cfg).__name__}")
    specs: dict = {}
    if cfg.image_keys:
        specs["images"] = {name: _image_encoder_spec(cfg) for name in cfg.image_keys}
    if cfg.mlp_dims:
        dims = (sum(d for _, d in cfg.low_dim),) + cfg.mlp_dims
        specs["mlp"] = {f"layer{i}": L.linear_spec(dims[i], dims[i + 1]) for i in range(len(cfg.mlp_dims))}
    return specs


def init(key: Array, cfg: EncoderConfig, *, dtype: Any = jnp.float32) -> Params:
    """Encoder parameters (their own tree, for a separate learning rate); see param_specs."""
    return L.materialize(key, param_specs(cfg), dtype=dtype)


def _compute_dtype(cd: Any) -> Any:
    try:
        dt = jnp.dtype(cd)
    except TypeError:
        dt = None
    if dt is None or dt.name not in ("float32", "bfloat16", "float64"):
        raise ValueError(f"compute_dtype must be None, 'float32', 'bfloat16' or 'float64'; got {cd!r}")
    return dt


def _as_dict(cfg: EncoderConfig, obs: Any) -> Mapping[str, Any]:
    if isinstance(obs, Mapping):
        missing = [k for k in cfg.keys if k not in obs]
        if missing:
            raise ValueError(f"obs is missing key(s) {missing}; the encoder expects {list(cfg.keys)}")
        return obs
    if len(cfg.keys) != 1:
        raise ValueError(f"obs must be a dict with keys {list(cfg.keys)}; got a bare array")
    return {cfg.keys[0]: obs}


def _dtype(x: Any) -> Any:
    return jnp.dtype(x.dtype) if hasattr(x, "dtype") else np.asarray(x).dtype


def _check_obs(cfg: EncoderConfig, obs: Mapping[str, Any]) -> int:
    """Validate shapes / dtypes / values; returns the batch size."""
    batch = None
    for k, d in cfg.low_dim:
        x = obs[k]
        V.check_shape(f"obs[{k!r}]", x, (None, cfg.n_obs_steps, d), "[B, n_obs_steps, dim]")
        if _dtype(x).kind != "f":
            raise ValueError(f"obs[{k!r}] must be a float array (normalised low-dim obs); got dtype {x.dtype}")
        V.check_finite(f"obs[{k!r}]", x)
        batch = np.shape(x)[0] if batch is None else batch
        if np.shape(x)[0] != batch:
            raise ValueError(f"obs[{k!r}] has batch {np.shape(x)[0]}, other keys have {batch}")
    for k in cfg.image_keys:
        x = obs[k]
        V.check_shape(f"obs[{k!r}]", x, (None, cfg.n_obs_steps, None, None, 3), "[B, n_obs_steps, H, W, 3] (RGB)")
        hh, ww = np.shape(x)[2:4]
        if min(hh, ww) < MIN_IMAGE_SIZE:
            raise ValueError(f"obs[{k!r}] images must be at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE}; got {hh}x{ww}")
        dt = _dtype(x)
        if dt != jnp.uint8 and dt.kind != "f":
            raise ValueError(f"obs[{k!r}] must be uint8 or float in [0, 1]; got dtype {dt}")
        if dt.kind == "f" and not V.is_traced(x):
            V.check_finite(f"obs[{k!r}]", x)
            arr = np.asarray(x)
            if arr.size and (arr.min() < 0.0 or arr.max() > 1.0):
                raise ValueError(f"obs[{k!r}] float images must lie in [0, 1]; got range "
                                 f"[{float(arr.min()):g}, {float(arr.max()):g}]")
        batch = np.shape(x)[0] if batch is None else batch
        if np.shape(x)[0] != batch:
            raise ValueError(f"obs[{k!r}] has batch {np.shape(x)[0]}, other keys have {batch}")
    return int(batch)


def check_obs(cfg: EncoderConfig, obs: Any) -> int:
    """Validate obs (dict or bare array) against cfg as `apply` does; returns the batch size B."""
    return _check_obs(cfg, _as_dict(cfg, obs))


def apply(params: Params, cfg: EncoderConfig, obs: Any, *, compute_dtype: Any = None) -> Array:
    """obs (dict of [B, n_obs_steps, ...] arrays, or one array) -> features [B, feature_dim(cfg)].

    compute_dtype: dtype of the image trunk (default float32 / the params' dtype); group statistics
    stay in >= float32. Features come back in float32 (float64 under x64 with float64 params).
    """
    obs = _as_dict(cfg, obs)
    b = _check_obs(cfg, obs)
    t = cfg.n_obs_steps
    leaves = jax.tree_util.tree_leaves(params)
    pdt = leaves[0].dtype if leaves else jnp.asarray(obs[cfg.low_dim[0][0]]).dtype
    cdt = pdt if compute_dtype is None else _compute_dtype(compute_dtype)
    parts = []
    for k in cfg.image_keys:
        x = jnp.asarray(obs[k])
        hh, ww = x.shape[2:4]
        x = x.reshape(b * t, hh, ww, 3)
        x = x.astype(cdt) / 255.0 if x.dtype == jnp.uint8 else x.astype(cdt)
        parts.append(_image_encoder(params["images"][k], cfg, x).astype(pdt).reshape(b, t, -1))
    if cfg.low_dim:
        low = jnp.concatenate([jnp.asarray(obs[k]).astype(pdt) for k, _ in cfg.low_dim], axis=-1)  # [B, T, D]
        if cfg.mlp_dims:
            n = len(cfg.mlp_dims)
            for i in range(n):
                low = L.linear(params["mlp"][f"layer{i}"], low)
                if i < n - 1:
                    low = L.mish(low)
        parts.append(low)
    feats = jnp.concatenate(parts, axis=-1) if len(parts) > 1 else parts[0]
    return feats.reshape(b, t * feats.shape[-1])
