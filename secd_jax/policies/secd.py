"""SECD and its ablations (the SECD paper's Eq. 1-12 and its ablation rows) as one policy with variant switches.

    variant D: learned clock, loss = drift + lambda_phi clock + lambda_Q curve   (SECD, complete)
    variant C: learned clock, drift only                                          (w/o alignment)
    variant B: uniform clock h/(H-1), no clock head, drift + curve                (fixed clock)
    variant A: the U-Net's output is the chunk, drift only                        (Native Drifting)

Generator: encoder E(o) -> c [B, G]; the U-Net takes a latent z ~ N(0, I) `[H, Da]`, a constant index
(0) and c, and returns per-time-step features `[H, d0]` (the input of DP's final 1x1 conv). Two
zero-initialised linear heads read them: the curve head gives `[H, Da]` values resampled linearly to L
knots, the clock head gives H values resampled to H-1 logits (zero logits = uniform clock). Both come
from ONE network evaluation. Training draws K candidates per observation in one batched call.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping

import jax
import jax.numpy as jnp

from secd_jax import _validate as V
from secd_jax import clock as clock_lib
from secd_jax import decoder, drifting, losses
from secd_jax.nn import encoders, layers, unet
from secd_jax.policies.base import BackboneFields, Policy, normalize_obs_spec, resample_time, zero_linear

VARIANTS = ("A", "B", "C", "D")
POSITIVES = ("paired", "neighbors")
POSITIVE_SPACES = ("obs", "embedding")
NEIGHBOR_SOURCES = ("batch", "dataset")
# The continuous fields a sweep may trace (Policy.hparams, secd_jax.sweep): they only scale or shape the
# loss, never a shape or a program's structure (variant, H, K, L, the network and the sampler do).
HPARAMS = ("lambda_clock", "lambda_curve", "eta", "affinity_floor", "positive_temperature", "temperatures")


@dataclasses.dataclass(frozen=True)
class SECDConfig(BackboneFields):
    """SECD hyper-parameters (defaults: the paper's simulation settings); horizon H, n_obs_steps and
    network: `BackboneFields`.

    variant: 'A' | 'B' | 'C' | 'D' (see the module docstring).
    num_knots: L, curve knots (None = H).
    num_candidates: K generated samples per observation in training (8).
    eps, eta: clock floor and alignment smoothing (1e-4 each); eps < 1/(H-1).
    lambda_clock, lambda_curve: Eq. 12 weights (used by D; B uses lambda_curve; A and C use neither).
    num_curve_samples: J (None = H).
    temperatures: drifting kernel temperatures.
    per_timestep_drift: the per-time-step drifting variant instead of the flattened one.
    affinity_floor: the drifting estimator's affinity floor (1e-3 as the drifting paper's official drift_loss; 0 = its
      Algorithm 2). On the bimodal toy task the floor made SECD mean-seeking and 0 mode-seeking
      (one mode per run); see the README's notes on the method.
    curve_head_init: 'zero' (the paper: the initial curve is 0 for every latent) or 'default' (PyTorch's
      Linear init, as DP's output conv): with a zero curve every candidate starts identical, so the
      drifting field's repulsion between candidates starts at zero too (see the note in the README).
    positives: the drifting positives of each observation: 'paired' (the paper: its own expert chunk,
      P = 1) or 'neighbors' (its chunk plus the chunks of its num_positives - 1 nearest observations in
      the training batch, weighted by the kernel of `losses.neighbor_positives`). One positive cannot
      show the estimator several expert modes; neighbouring observations can (the expert-geometry issue).
    num_positives: P (1 with 'paired'; with 'neighbors' 1 <= P <= the batch size, and P = 1 is 'paired').
    positive_temperature: T of the neighbour kernel exp(-d / (T * mean neighbour distance)).
    positive_space: where neighbours are measured: 'obs' (the flattened normalised observation, all
      history steps) or 'embedding' (the encoder's output, detached and L2-normalised, as IDP).
      With DP's identity state encoder the embedding is the observation's direction only.
    neighbor_source: where the P-1 neighbours come from: 'batch' (the nearest observations of the
      training batch) or 'dataset' (the nearest windows of OTHER demonstrations in the whole training
      set, from an index the trainer builds once, `secd_jax.data.build_neighbor_index`; needs
      positive_space='obs', since an embedding moves while the network trains). On a full task a
      batch of 100 holds few like situations, so batch neighbours are other situations (measured on
      Cup Place: experiments/results/diagnostics/cup_place_positive_neighbours_cpu.json).
    latent_scale: inference only: the sampled latent is latent_scale * z, z ~ N(0, I) (1 = the paper;
      0 = the generator's output at z = 0, deterministic). Training always draws z ~ N(0, I). Below 1
      the policy commits less to the spread of the demonstrations (per-episode expert styles the
      observation cannot tell apart), as the truncation trick of GANs.
    """

    variant: str = "D"
    num_knots: int | None = None
    num_candidates: int = 8
    eps: float = 1e-4
    eta: float = 1e-4
    lambda_clock: float = 1.0
    lambda_curve: float = 1.0
    num_curve_samples: int | None = None
    temperatures: tuple[float, ...] = drifting.DEFAULT_TEMPERATURES
    per_timestep_drift: bool = False
    affinity_floor: float = drifting.AFFINITY_FLOOR
    curve_head_init: str = "zero"
    positives: str = "paired"
    num_positives: int = 1
    positive_temperature: float = 1.0
    positive_space: str = "obs"
    neighbor_source: str = "batch"
    latent_scale: float = 1.0

    # Fields that only change how a trained network is sampled: `secd eval` may set them on a checkpoint.
    INFERENCE_ONLY: ClassVar[tuple[str, ...]] = ("latent_scale",)

    def __post_init__(self):
        if self.curve_head_init not in ("zero", "default"):
            raise ValueError(f"SECDConfig.curve_head_init must be 'zero' or 'default'; got {self.curve_head_init!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"SECDConfig.variant must be one of {VARIANTS}; got {self.variant!r}")
        super().__post_init__()  # network, horizon, n_obs_steps
        if self.num_knots is not None:
            V.check_int("SECDConfig.num_knots", self.num_knots, min_value=2)
        if self.num_curve_samples is not None:
            V.check_int("SECDConfig.num_curve_samples", self.num_curve_samples, min_value=2)
        V.check_int("SECDConfig.num_candidates", self.num_candidates, min_value=1)
        V.check_float("SECDConfig.eps", self.eps, low=0.0, high=1.0 / (self.horizon - 1), high_inclusive=False)
        V.check_float("SECDConfig.eta", self.eta, low=0.0)
        V.check_float("SECDConfig.lambda_clock", self.lambda_clock, low=0.0)
        V.check_float("SECDConfig.lambda_curve", self.lambda_curve, low=0.0)
        V.check_float("SECDConfig.affinity_floor", self.affinity_floor, low=0.0)
        V.check_float("SECDConfig.latent_scale", self.latent_scale, low=0.0)
        temps = tuple(self.temperatures)
        if not temps:
            raise ValueError("SECDConfig.temperatures must be non-empty")
        for t in temps:
            V.check_float("SECDConfig.temperatures", t, low=0.0, low_inclusive=False)
        object.__setattr__(self, "temperatures", temps)
        if self.positives not in POSITIVES:
            raise ValueError(f"SECDConfig.positives must be one of {POSITIVES}; got {self.positives!r}")
        V.check_int("SECDConfig.num_positives", self.num_positives, min_value=1)
        if self.positives == "paired" and self.num_positives != 1:
            raise ValueError(f"SECDConfig.num_positives={self.num_positives} needs positives='neighbors' "
                             "('paired' is the one paired chunk, P = 1)")
        V.check_float("SECDConfig.positive_temperature", self.positive_temperature, low=0.0, low_inclusive=False)
        if self.positive_space not in POSITIVE_SPACES:
            raise ValueError(f"SECDConfig.positive_space must be one of {POSITIVE_SPACES}; got {self.positive_space!r}")
        if self.neighbor_source not in NEIGHBOR_SOURCES:
            raise ValueError(f"SECDConfig.neighbor_source must be one of {NEIGHBOR_SOURCES}; got {self.neighbor_source!r}")
        if self.positives == "neighbors" and self.neighbor_source == "dataset" and self.positive_space != "obs":
            raise ValueError("SECDConfig.neighbor_source='dataset' needs positive_space='obs': the index is built once "
                             "before training, and the encoder's embedding moves while the network trains")

    @property
    def dataset_neighbors(self) -> int:
        """K of the training-set neighbour index the loss reads (batch keys 'neighbor_actions' /
        'neighbor_distance'); 0 when the positives need none."""
        if self.positives == "neighbors" and self.neighbor_source == "dataset":
            return self.num_positives - 1
        return 0

    @property
    def knots(self) -> int:
        return self.horizon if self.num_knots is None else self.num_knots

    @property
    def learned_clock(self) -> bool:
        return self.variant in ("C", "D")

    @property
    def uses_heads(self) -> bool:
        return self.variant != "A"

    @property
    def uses_clock_loss(self) -> bool:
        return self.variant == "D"

    @property
    def uses_curve_loss(self) -> bool:
        return self.variant in ("B", "D")

    @property
    def effective_lambdas(self) -> tuple[float, float]:
        """(lambda_clock, lambda_curve) actually used by this variant."""
        return (self.lambda_clock if self.uses_clock_loss else 0.0, self.lambda_curve if self.uses_curve_loss else 0.0)

    def unused_fields(self) -> tuple[str, ...]:
        """The fields this configuration's training and sampling never read (A has no heads, A and B no
        learned clock, only D and B alignment losses, eta needs a nonzero alignment weight; the neighbour
        settings need positives='neighbors', the kernel's temperature P > 1), so a results table does not
        list them as its settings and a sweep refuses them."""
        unused = set()
        if not self.uses_heads:
            unused |= {"num_knots", "curve_head_init"}
        if not self.learned_clock:  # eps and eta shape the learned clock and its alignment targets only
            unused |= {"eps", "eta"}
        if not self.uses_clock_loss:
            unused.add("lambda_clock")
        if not self.uses_curve_loss:
            unused |= {"lambda_curve", "num_curve_samples"}
        lam_clock, lam_curve = self.effective_lambdas
        if lam_clock == 0 and lam_curve == 0:  # no alignment term enters the loss: no targets are made
            unused.add("eta")
        if lam_curve == 0:
            unused.add("num_curve_samples")
        if self.positives == "paired":
            unused |= {"positive_temperature", "positive_space", "neighbor_source"}
        elif self.num_positives == 1:  # the paired chunk alone: its kernel weight is 1 at any temperature
            unused.add("positive_temperature")
        return tuple(sorted(unused))


def make(cfg: SECDConfig, obs_spec: Any, action_dim: int) -> Policy:
    """Build the SECD policy (any variant) for observations `obs_spec` and `action_dim`-D actions."""
    if not isinstance(cfg, SECDConfig):
        raise ValueError(f"cfg must be a SECDConfig; got {type(cfg).__name__}")
    spec = normalize_obs_spec(obs_spec)
    action_dim = V.check_int("action_dim", action_dim, min_value=1)
    enc_cfg = cfg.network.encoder_config(spec, cfg.n_obs_steps)
    unet_cfg = cfg.network.unet_config(action_dim, encoders.feature_dim(enc_cfg))
    h, da, d0 = cfg.horizon, action_dim, cfg.network.down_dims[0]

    def init_fn(key):
        k_enc, k_unet = jax.random.split(key)
        net = unet.init(k_unet, unet_cfg)
        params = {"encoder": encoders.init(k_enc, enc_cfg), "unet": net}
        if cfg.uses_heads:
            # The heads replace DP's final 1x1 conv, so it is not a parameter of B/C/D.
            net["final"] = {"block": net["final"]["block"]}
            curve_head = zero_linear(d0, da)
            if cfg.curve_head_init == "default":
                curve_head = layers.init_linear(jax.random.fold_in(k_unet, 1), d0, da)
            params["heads"] = {"curve": curve_head}
            if cfg.learned_clock:
                params["heads"]["clock"] = zero_linear(d0, 1)
        return params

    def generate(params, obs, z):
        """obs batch B, z `[B, K, H, Da]` -> dict of coeffs/logits/actions `[B, K, ...]` (one U-Net call)."""
        return _generate(params, encoders.apply(params["encoder"], enc_cfg, obs), z)

    def _generate(params, cond, z):
        """`generate` from the encoder's features cond `[B, G]` (the loss reuses them for neighbours)."""
        b, k = z.shape[:2]
        cond = jnp.repeat(cond, k, axis=0)
        index = jnp.zeros((b * k,), jnp.float32)  # one-step generator: a constant index
        sample = z.reshape(b * k, h, da)
        out = {}
        if not cfg.uses_heads:
            actions = unet.apply(params["unet"], unet_cfg, sample, index, cond)
            out["actions"] = actions.reshape(b, k, h, da)
            return out
        feats = unet.apply_features(params["unet"], unet_cfg, sample, index, cond)  # [BK, H, d0]
        feats = feats.astype(jnp.float32)
        coeffs = resample_time(layers.linear(params["heads"]["curve"], feats), cfg.knots)  # [BK, L, Da]
        out["coeffs"] = coeffs.reshape(b, k, cfg.knots, da)
        if cfg.learned_clock:
            logits = resample_time(layers.linear(params["heads"]["clock"], feats), h - 1)[..., 0]  # [BK, H-1]
            out["logits"] = logits.reshape(b, k, h - 1)
            out["phi"] = clock_lib.nodes_from_increments(clock_lib.increments_unchecked(out["logits"], cfg.eps))
            out["actions"] = decoder.decode(out["coeffs"], out["logits"], cfg.eps)
        else:
            out["phi"] = jnp.broadcast_to(clock_lib.uniform_nodes(h), (b, k, h))
            out["actions"] = decoder.decode_uniform(out["coeffs"], h)
        return out

    def _positive_features(obs, cond):
        """`[B, F]` points whose distances pick each observation's neighbours (SECDConfig.positive_space)."""
        if cfg.positive_space == "embedding":
            e = jax.lax.stop_gradient(cond.astype(jnp.float32))
            return e / jnp.maximum(jnp.linalg.norm(e, axis=-1, keepdims=True), 1e-12)
        leaves = jax.tree_util.tree_leaves(obs)  # dict leaves in sorted-key order
        return jnp.concatenate([jnp.asarray(x, jnp.float32).reshape(x.shape[0], -1) for x in leaves], axis=-1)

    def _batch_size(obs):
        leaf = jax.tree_util.tree_leaves(obs)[0]
        return leaf.shape[0]

    def loss_fn(params, batch, key, hparams=None):
        # hparams: a sweep's traced values of HPARAMS fields (secd_jax.sweep); the rest stay constants
        hp = dict(hparams or {})
        unknown = sorted(set(hp) - set(HPARAMS))
        if unknown:
            raise ValueError(f"SECD's loss traces only {HPARAMS}; got {unknown}")
        value = lambda name: hp[name] if name in hp else getattr(cfg, name)
        temperatures = cfg.temperatures
        if "temperatures" in hp:  # [R] traced: R (the number of kernels) stays static
            temperatures = tuple(hp["temperatures"][i] for i in range(len(cfg.temperatures)))
        expert = jnp.asarray(batch["actions"], jnp.float32)
        b = expert.shape[0]
        z = jax.random.normal(key, (b, cfg.num_candidates, h, da), jnp.float32)
        cond = encoders.apply(params["encoder"], enc_cfg, batch["obs"])  # [B, G]
        out = _generate(params, cond, z)
        lam_clock, lam_curve = cfg.effective_lambdas
        lam_clock, lam_curve = hp.get("lambda_clock", lam_clock), hp.get("lambda_curve", lam_curve)
        positive_temperature = value("positive_temperature")
        positives = weights = None  # 'paired': the paired chunk, exactly as before the option existed
        if cfg.dataset_neighbors:
            if "neighbor_actions" not in batch or "neighbor_distance" not in batch:
                raise ValueError(f"neighbor_source='dataset' reads batch['neighbor_actions'] [B, {cfg.dataset_neighbors}, H, Da] "
                                 f"and batch['neighbor_distance']: build the dataset's index first, "
                                 f"secd_jax.data.build_neighbor_index(dataset, {cfg.dataset_neighbors})")
            positives, weights = losses.indexed_positives(
                expert, batch["neighbor_actions"], batch["neighbor_distance"], positive_temperature)
        elif cfg.positives == "neighbors":
            positives, weights, _ = losses.neighbor_positives(
                _positive_features(batch["obs"], cond), expert, cfg.num_positives, positive_temperature)
        loss, metrics = losses.secd_objective(
            out["actions"],
            expert,
            coeffs=out.get("coeffs"),
            phi=out.get("phi") if cfg.learned_clock else None,
            eps=cfg.eps,
            eta=value("eta"),
            lambda_clock=lam_clock,
            lambda_curve=lam_curve,
            num_curve_samples=cfg.num_curve_samples,
            temperatures=temperatures,
            per_timestep=cfg.per_timestep_drift,
            uniform_clock=not cfg.learned_clock,
            affinity_floor=value("affinity_floor"),
            positives=positives,
            positive_weights=weights,
        )
        if weights is not None:
            metrics["positive_weight_mean"] = jnp.mean(weights[:, 1:]) if cfg.num_positives > 1 else jnp.ones(())
        if "phi" in out:
            metrics["clock_min_increment"] = jnp.min(jnp.diff(out["phi"], axis=-1))
        return loss, metrics

    def sample_fn(params, obs, key, *, return_clock: bool = False):
        """ONE latent per observation, ONE network evaluation: actions `[B, H, Da]` (and phi `[B, H]`)."""
        b = _batch_size(obs)
        z = cfg.latent_scale * jax.random.normal(key, (b, 1, h, da), jnp.float32)
        out = generate(params, obs, z)
        actions = out["actions"][:, 0]
        if return_clock:
            phi = out["phi"][:, 0] if "phi" in out else jnp.broadcast_to(clock_lib.uniform_nodes(h), (b, h))
            return actions, phi
        return actions

    return Policy.create(f"secd-{cfg.variant}", cfg, spec, da, nfe=1, init_fn=init_fn, loss_fn=loss_fn,
                         sample_fn=sample_fn, encoder_cfg=enc_cfg, generate=generate, has_clock=cfg.learned_clock,
                         dataset_neighbors=cfg.dataset_neighbors, hparams=HPARAMS)
