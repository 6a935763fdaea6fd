"""The one policy surface every method implements, and the network pieces they share.

A `Policy` bundles pure functions with a method's config:

    policy = secd.make(SECDConfig(variant="D"), obs_spec={"state": (20,)}, action_dim=10)
    params = policy.init(key)                                  # {'encoder': ..., 'unet': ..., ...}
    loss, metrics = policy.loss(params, batch, key)             # batch: {'obs', 'actions' [B, H, Da]}
    actions = policy.sample(params, obs, key)                   # [B, H, Da], normalised space
    policy.nfe                                                  # network evaluations per chunk

Every family's config carries the backbone fields (`BACKBONE_FIELDS`: horizon, n_obs_steps, network):
in itself (it inherits `BackboneFields`) or, for a distilled method (`Distilled`: cp, onedp), in its
teacher's config, the one backbone student and teacher share. `backbone_config(cfg)` says which.

Observations and actions are in the normalised space of the training set (the trainer and evaluator
own the normalisers). `obs` is a dict {key: [B, n_obs_steps, *shape]} or, for a single-key spec, the
array itself. `Policy.sample` validates concrete inputs and runs a cached jitted function;
`Policy.sample_fn` / `loss_fn` are the raw pure functions for composing inside larger compiled
programs (the trainer's step, the evaluator's scan).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import _validate as V
from secd_jax import curve
from secd_jax.nn import encoders, layers, unet
from secd_jax.nn.unet import COMPUTE_DTYPES  # one list of the dtypes the U-Net computes in

ObsSpec = Mapping[str, tuple[int, ...]]


def normalize_obs_spec(obs_spec: Any) -> tuple[tuple[str, tuple[int, ...]], ...]:
    """{key: per-step shape} -> a sorted-by-insertion tuple of (key, shape); low-dim keys are (D,), images (H, W, 3)."""
    if isinstance(obs_spec, int):
        obs_spec = {"state": (obs_spec,)}
    if not isinstance(obs_spec, Mapping) or not obs_spec:
        raise ValueError(f"obs_spec must be a non-empty mapping {{key: per-step shape}}; got {obs_spec!r}")
    out = []
    for key, shape in obs_spec.items():
        shape = (shape,) if isinstance(shape, int) else tuple(int(s) for s in shape)
        if len(shape) not in (1, 3) or any(s < 1 for s in shape) or (len(shape) == 3 and shape[-1] != 3):
            raise ValueError(f"obs_spec[{key!r}] must be (dim,) for a low-dim key or (H, W, 3) for RGB; got {shape}")
        out.append((str(key), shape))
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """The generator network shared by every method: encoder + DP's conditional U-Net.

    down_dims, kernel_size, n_groups, embed_dim, cond_predict_scale: DP's ConditionalUnet1D knobs.
    mlp_dims: optional state-MLP widths of the encoder (() = DP's low-dim convention).
    image_*: the ResNet image encoder (used only for image keys in the obs spec).
    compute_dtype: None/'float32' or 'bfloat16' (float32 params, bf16 matmuls/convs).
    conv_impl: 'xla', 'im2col' (same numbers) or 'auto', the measured faster one: im2col on every
      backend. On the CPU XLA's convolutions inside `lax.scan`/while loops run several times slower
      than outside them; on the GPU im2col was the faster at batch-1 sampling and in training, and
      under vmap over seeds an XLA convolution becomes one grouped convolution while im2col stays
      batched matrix products (benchmarks/results/policy_gpu_h100.json, seeds_conv_impl_gpu_h100.json).
    fuse_film, split_skip: U-Net speed switches with the same function and parameters (see UNetConfig).
    """

    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    embed_dim: int = 256
    cond_predict_scale: bool = True
    mlp_dims: tuple[int, ...] = ()
    image_widths: tuple[int, ...] = (64, 128, 256, 512)
    image_feature_dim: int = 64
    compute_dtype: str | None = None
    conv_impl: str = "auto"
    fuse_film: bool = False
    split_skip: bool = False

    def __post_init__(self):
        dims = tuple(V.check_int(f"NetworkConfig.down_dims[{i}]", d, min_value=1) for i, d in enumerate(self.down_dims))
        if not dims:
            raise ValueError("NetworkConfig.down_dims must have at least one level")
        object.__setattr__(self, "down_dims", dims)
        object.__setattr__(self, "mlp_dims", tuple(self.mlp_dims))
        object.__setattr__(self, "image_widths", tuple(self.image_widths))
        if self.conv_impl not in ("auto", "xla", "im2col"):
            raise ValueError(f"NetworkConfig.conv_impl must be 'auto', 'xla' or 'im2col'; got {self.conv_impl!r}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"NetworkConfig.compute_dtype must be one of {COMPUTE_DTYPES}; got {self.compute_dtype!r}")

    def resolved_conv_impl(self) -> str:
        return "im2col" if self.conv_impl == "auto" else self.conv_impl

    def encoder_config(self, obs_spec, n_obs_steps: int) -> encoders.EncoderConfig:
        low = tuple((k, s[0]) for k, s in obs_spec if len(s) == 1)
        images = tuple(k for k, s in obs_spec if len(s) == 3)
        return encoders.EncoderConfig(
            low_dim=low,
            image_keys=images,
            n_obs_steps=n_obs_steps,
            mlp_dims=self.mlp_dims if low else (),
            image_widths=self.image_widths,
            image_feature_dim=self.image_feature_dim,
        )

    def unet_config(self, action_dim: int, global_cond_dim: int, *, second_index_embedding: bool = False) -> unet.UNetConfig:
        return unet.UNetConfig(
            input_dim=action_dim,
            global_cond_dim=global_cond_dim,
            diffusion_step_embed_dim=self.embed_dim,
            down_dims=self.down_dims,
            kernel_size=self.kernel_size,
            n_groups=self.n_groups,
            cond_predict_scale=self.cond_predict_scale,
            second_index_embedding=second_index_embedding,
            conv_impl=self.resolved_conv_impl(),
            compute_dtype=self.compute_dtype,
            fuse_film=self.fuse_film,
            split_skip=self.split_skip,
        )


def check_horizon(name: str, horizon: int, num_levels: int) -> int:
    """The U-Net halves the time axis num_levels-1 times: H must be divisible by 2**(levels-1)."""
    horizon = V.check_int(name, horizon, min_value=2)
    factor = 2 ** (num_levels - 1)
    if horizon % factor:
        raise ValueError(f"{name} must be divisible by {factor} (the U-Net downsamples {num_levels - 1} times); got {horizon}")
    return horizon


def check_network(owner: str, network: Any, horizon: int) -> None:
    """Config validation: `network` is a NetworkConfig and `horizon` suits its number of U-Net levels."""
    if not isinstance(network, NetworkConfig):
        raise ValueError(f"{owner}.network must be a NetworkConfig; got {type(network).__name__}")
    check_horizon(f"{owner}.horizon", horizon, len(network.down_dims))


@dataclasses.dataclass(frozen=True)
class BackboneFields:
    """The fields every family's config has (a family's config inherits them; they come first in its
    `dataclasses.fields`, so in `config.to_dict` output too; saved configs are read back by name).

    horizon: H, commands per chunk (divisible by 2**(levels-1) = 4 for the default U-Net).
    n_obs_steps: observation history (2).
    network: the encoder + U-Net settings.
    """

    horizon: int = 16
    n_obs_steps: int = 2
    network: NetworkConfig = NetworkConfig()

    def __post_init__(self):
        owner = type(self).__name__
        check_network(owner, self.network, self.horizon)
        V.check_int(f"{owner}.n_obs_steps", self.n_obs_steps, min_value=1)


# The ONE list of the backbone field names (`policy.network.*`, `policy.horizon` and `policy.n_obs_steps`
# mean the same for every method; a teacher and its student must agree on them).
BACKBONE_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(BackboneFields))


class Distilled:
    """Mixin of a distilled method's config (cp, onedp). Its dataclass declares `teacher`: the config of
    the family it is distilled from, whose backbone the student shares, so the backbone fields are read
    (and `backbone_config` / `replace_backbone` / `config.replace_path` write them) there."""

    @property
    def horizon(self) -> int:
        return self.teacher.horizon

    @property
    def n_obs_steps(self) -> int:
        return self.teacher.n_obs_steps

    @property
    def network(self) -> NetworkConfig:
        return self.teacher.network


def backbone_config(cfg: Any) -> BackboneFields:
    """The config that holds `cfg`'s backbone fields: cfg itself, or its teacher's for a distilled method."""
    if isinstance(cfg, BackboneFields):
        return cfg
    if isinstance(cfg, Distilled):
        return backbone_config(cfg.teacher)
    raise ValueError(f"{type(cfg).__name__} is not a policy config (no {', '.join(BACKBONE_FIELDS)})")


def backbone_fields(cfg: Any) -> dict[str, Any]:
    """{horizon, n_obs_steps, network} of any family's config (a distilled one's come from its teacher)."""
    held = backbone_config(cfg)
    return {k: getattr(held, k) for k in BACKBONE_FIELDS}


def map_backbone(cfg: Any, fn: Callable[[BackboneFields], BackboneFields]) -> Any:
    """`cfg` with `fn` applied to the config holding its backbone fields (see `backbone_config`)."""
    if isinstance(cfg, Distilled):
        return dataclasses.replace(cfg, teacher=map_backbone(cfg.teacher, fn))
    return fn(backbone_config(cfg))


def replace_backbone(cfg: Any, **fields) -> Any:
    """`cfg` with backbone fields (horizon / n_obs_steps / network) replaced wherever it keeps them."""
    unknown = sorted(set(fields) - set(BACKBONE_FIELDS))
    if unknown:
        raise ValueError(f"{unknown} are not backbone fields; those are {', '.join(BACKBONE_FIELDS)}")
    return map_backbone(cfg, lambda held: dataclasses.replace(held, **fields))


def validate_obs(encoder_cfg: encoders.EncoderConfig, obs: Any) -> int:
    """Shape / dtype / finiteness checks on concrete observations; returns the batch size."""
    return encoders.check_obs(encoder_cfg, obs)


def validate_actions(actions: Any, horizon: int, action_dim: int) -> None:
    V.check_shape("batch['actions']", actions, (None, horizon, action_dim), "[B, H, Da]")
    if np.dtype(getattr(actions, "dtype", np.float32)).kind != "f":
        raise ValueError(f"batch['actions'] must be a float array; got dtype {actions.dtype}")
    V.check_finite("batch['actions']", actions)


def zero_linear(in_features: int, out_features: int, dtype=jnp.float32) -> dict:
    """A Linear layer with zero weight and bias (SECD's heads start at a uniform clock and zero curve)."""
    p = layers.init_linear(jax.random.PRNGKey(0), in_features, out_features, dtype=dtype)
    return jax.tree.map(jnp.zeros_like, p)


def resample_time(values: jax.Array, length: int) -> jax.Array:
    """Linear resampling along axis -2: `[..., T, C]` -> `[..., length, C]` (endpoints kept)."""
    if values.shape[-2] == length:
        return values
    return curve.evaluate_unchecked(values, curve.uniform_samples(length, values.dtype))


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A method behind the common surface (see the module docstring). Hashable by identity.

    Families build it with `Policy.create`. Besides the common surface, named optional fields expose a
    family's pieces for tests, diagnostics and benchmarks (None / empty where a family has none):

    has_clock: True when sample_fn accepts return_clock=True and returns (actions, phi [B, H]): SECD with a
      learned clock. The evaluator and the deployment controller ask for a clock only then.
    backbone: the `secd_jax.policies.backbone.Backbone` (encoder + U-Net; params {'encoder', 'unet'}) of
      the U-Net families: dp, flow, mp1, edm, idp, mip; cp: the student's (two-index) network; onedp: the network
      of the generator, psi and the teacher. None for SECD (its U-Net feeds its own heads).
    generate: the one-step generator. SECD: (params, obs, z `[B, K, H, Da]`) -> {'actions' `[B, K, H, Da]`,
      and with heads 'coeffs' `[B, K, L, Da]`, 'phi' `[B, K, H]`, with a learned clock 'logits'
      `[B, K, H-1]`} (one U-Net call); onedp: (params['generator'], obs, z `[B, H, Da]`) -> actions
      `[B, H, Da]` (unclipped x0-prediction at t_init).
    dataset_neighbors: K > 0 when loss_fn reads each window's K nearest training windows of other
      demonstrations from the batch ('neighbor_actions' `[B, K, H, Da]`, 'neighbor_distance' `[B, K]`):
      the trainer then builds the dataset's index once (`secd_jax.data.build_neighbor_index`). SECD's
      neighbor_source='dataset'; 0 for every other policy.
    lr_groups: the per-subtree learning rates {params path prefix: lr} of the method's paper (onedp:
      {'generator': 1e-6}); the trainer reads them from TrainConfig.lr_groups, which the registry's
      training defaults set (`registry.train_defaults`).
    hparams: the config fields a sweep may trace (`secd_jax.sweep`): loss_fn then takes a fourth argument
      {field: value} whose values (traced scalars; `[R]` for a tuple field such as SECD's temperatures)
      replace the config's constants in the loss, so one compiled program trains every value. Without it
      (the default) loss_fn(params, batch, key) is the program it always was. SECD: lambda_clock,
      lambda_curve, eta, affinity_floor, positive_temperature, temperatures; () for families without.
    internals: family-specific functions and constants, keyed by `INTERNALS` below.
    """

    name: str
    cfg: Any
    obs_spec: tuple[tuple[str, tuple[int, ...]], ...]
    action_dim: int
    horizon: int
    n_obs_steps: int
    nfe: int
    init_fn: Callable[[jax.Array], Any]
    loss_fn: Callable[[Any, Mapping[str, Any], jax.Array], tuple[jax.Array, dict]]
    sample_fn: Callable[..., Any]
    encoder_cfg: encoders.EncoderConfig
    has_clock: bool = False
    backbone: Any = None
    generate: Callable[..., Any] | None = None
    dataset_neighbors: int = 0
    lr_groups: Mapping[str, float] = dataclasses.field(default_factory=dict)
    hparams: tuple[str, ...] = ()
    internals: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    # The keys of `internals`, per family (the only ones a family may set).
    INTERNALS = {
        "schedule": "dp: the DDPM noise schedule (`secd_jax.policies.schedules.Schedule`)",
        "denoise": "edm: the EDM denoiser D(params, cond [B, G], x [B, H, Da], sigma [B]) -> x0 [B, H, Da]",
        "G": "cp: the CTM student G(params, cond [B, G], x [B, H, Da], t [B], s [B]) -> x_s [B, H, Da]",
        "target": "mp1: (params, obs, z, t [B], r [B], v [B, H, Da]) -> (u, its stopped MeanFlow target), [B, H, Da] each",
        "geometry": "idp: (params, obs, actions [B, H, Da]) -> the detached local-precision excess M [B, H, Da] (diagonal)",
    }

    def __post_init__(self):
        unknown = sorted(set(self.internals) - set(self.INTERNALS))
        if unknown:
            raise ValueError(f"Policy.internals keys {unknown} are not documented in Policy.INTERNALS")

    @classmethod
    def create(cls, name: str, cfg: Any, obs_spec: Sequence, action_dim: int, *, nfe: int, loss_fn: Callable,
               sample_fn: Callable, backbone: Any = None, init_fn: Callable | None = None,
               encoder_cfg: encoders.EncoderConfig | None = None, **named) -> "Policy":
        """A family's Policy with the fields every family fills alike: horizon and n_obs_steps from the
        config's backbone fields (`backbone_config`), init_fn and encoder_cfg from `backbone` (a
        `Backbone`) unless given. obs_spec: the normalised spec (`normalize_obs_spec`). named: has_clock,
        generate, dataset_neighbors, lr_groups, hparams, internals."""
        held = backbone_config(cfg)
        if init_fn is None or encoder_cfg is None:
            if backbone is None:
                raise ValueError("Policy.create needs init_fn and encoder_cfg when no backbone is given")
            init_fn = backbone.init if init_fn is None else init_fn
            encoder_cfg = backbone.enc_cfg if encoder_cfg is None else encoder_cfg
        return cls(name=name, cfg=cfg, obs_spec=obs_spec, action_dim=action_dim, horizon=held.horizon,
                   n_obs_steps=held.n_obs_steps, nfe=nfe, init_fn=init_fn, loss_fn=loss_fn, sample_fn=sample_fn,
                   encoder_cfg=encoder_cfg, backbone=backbone, **named)

    def init(self, key: jax.Array):
        return self.init_fn(key)

    def validate_batch(self, batch: Mapping[str, Any]) -> None:
        if not isinstance(batch, Mapping) or "obs" not in batch or "actions" not in batch:
            raise ValueError("batch must be a dict with 'obs' and 'actions'")
        b = validate_obs(self.encoder_cfg, batch["obs"])
        validate_actions(batch["actions"], self.horizon, self.action_dim)
        if np.shape(batch["actions"])[0] != b:
            raise ValueError(f"batch['actions'] has batch {np.shape(batch['actions'])[0]} but obs has {b}")

    def loss(self, params, batch: Mapping[str, Any], key: jax.Array):
        self.validate_batch(batch)
        return self._jitted("loss", self.loss_fn)(params, batch, key)

    def sample(self, params, obs, key: jax.Array, **kwargs):
        validate_obs(self.encoder_cfg, obs)
        fn = self._jitted(("sample",) + tuple(sorted(kwargs.items())), lambda p, o, k: self.sample_fn(p, o, k, **kwargs))
        return fn(params, obs, key)

    def _jitted(self, name, fn):
        cache = self.__dict__.setdefault("_jit_cache", {})
        if name not in cache:
            cache[name] = jax.jit(fn)
        return cache[name]

    def param_count(self, params) -> int:
        return layers.count_params(params)
