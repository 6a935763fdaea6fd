"""Diffusion Policy (DP): epsilon-prediction DDPM with the squaredcos_cap_v2 schedule (BASELINES.md 3.1).

Training (100 train steps): t ~ U{0..99}, e ~ N(0, I), x_t = sqrt(ab_t) a + sqrt(1 - ab_t) e,
loss = MSE(eps_hat(x_t, t, o), e); the integer t is fed to the U-Net's index embedding.

Samplers (one compiled function each; the encoder runs once, the denoising loop is a `lax.fori_loop`):
  'ddpm': 100 steps t = 99..0, fixed_small variance, x0 clipped to [-1, 1], no noise at t = 0 (NFE 100).
  'ddim': n steps on the timesteps [(n-1) r, ..., r, 0], r = 100 // n, eta 0, x0 clipped (NFE n);
          n = 1 gives [0]: the network sees pure noise labelled t = 0 and returns (almost) that noise,
          which is why one-step DDIM fails (the literature's observation, kept on purpose).

This module also holds what the other baselines share: `Backbone` (encoder + U-Net with the observation
features computed once per chunk) and the schedule helpers OneDP reuses.

Conventions follow diffusers' DDPMScheduler / DDIMScheduler as configured by DP (steps_offset 0,
set_alpha_to_one True, clip_sample True): betas are computed in float64 and stored in float32 like
diffusers does; alphas_cumprod is the float32 cumulative product.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import _validate as V
from secd_jax.nn import encoders, unet
from secd_jax.policies.base import NetworkConfig, Policy, check_horizon, normalize_obs_spec

SAMPLERS = ("ddpm", "ddim")


# ------------------------------------------------------------------------------------------ backbone
@dataclasses.dataclass(frozen=True)
class Backbone:
    """Encoder + conditional U-Net, shared by every iterative / distilled baseline.

    params: {'encoder': ..., 'unet': ...}. `encode` runs once per chunk; `apply` is one network evaluation.
    """

    enc_cfg: encoders.EncoderConfig
    unet_cfg: unet.UNetConfig

    def init(self, key: jax.Array) -> dict:
        k_enc, k_unet = jax.random.split(key)
        return {"encoder": encoders.init(k_enc, self.enc_cfg), "unet": unet.init(k_unet, self.unet_cfg)}

    def encode(self, params, obs) -> jax.Array:
        """obs (dict or array) -> observation features `[B, G]`."""
        return encoders.apply(params["encoder"], self.enc_cfg, obs)

    def apply(self, params, cond, x, t, t2=None) -> jax.Array:
        """cond `[B, G]`, x `[B, H, Da]`, t (and t2) `[B]` or scalar -> `[B, H, Da]`."""
        return unet.apply(params["unet"], self.unet_cfg, x, t, cond, t2)

    def apply_with_down(self, params, cond, x, t, t2=None):
        """Output `[B, H, Da]` and the down-level maps (entry l: `[B, H / 2**l, d_l]`) of one evaluation."""
        feats, down = unet.apply_features(params["unet"], self.unet_cfg, x, t, cond, t2, return_down=True)
        return unet.apply_head(params["unet"], self.unet_cfg, feats), down


def make_backbone(network: NetworkConfig, spec, n_obs_steps: int, action_dim: int, *,
                  second_index_embedding: bool = False) -> Backbone:
    enc_cfg = network.encoder_config(spec, n_obs_steps)
    unet_cfg = network.unet_config(action_dim, encoders.feature_dim(enc_cfg), second_index_embedding=second_index_embedding)
    return Backbone(enc_cfg, unet_cfg)


def batch_size(obs) -> int:
    return jax.tree_util.tree_leaves(obs)[0].shape[0]


def check_network(owner: str, network: Any, horizon: int) -> None:
    if not isinstance(network, NetworkConfig):
        raise ValueError(f"{owner}.network must be a NetworkConfig; got {type(network).__name__}")
    check_horizon(f"{owner}.horizon", horizon, len(network.down_dims))


# ------------------------------------------------------------------------------------------ schedule
class Schedule(NamedTuple):
    """betas, alphas = 1 - betas, alphas_cumprod (ab): `[T]` each."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array


def squaredcos_cap_v2_betas(num_steps: int) -> np.ndarray:
    """beta_i = min(1 - ab((i+1)/T) / ab(i/T), 0.999), ab(t) = cos(((t + 0.008)/1.008) pi/2)^2 (float64 `[T]`)."""
    num_steps = V.check_int("num_steps", num_steps, min_value=1)
    ab = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    return np.array([min(1 - ab((i + 1) / num_steps) / ab(i / num_steps), 0.999) for i in range(num_steps)], np.float64)


def make_schedule(num_steps: int = 100, dtype: Any = jnp.float32) -> Schedule:
    """The DDPM schedule in `dtype` (float32 = diffusers: betas cast from float64, cumprod in float32)."""
    betas = np.asarray(squaredcos_cap_v2_betas(num_steps), dtype=np.dtype(dtype))
    alphas = (1.0 - betas).astype(betas.dtype)
    return Schedule(jnp.asarray(betas), jnp.asarray(alphas), jnp.asarray(np.cumprod(alphas, dtype=betas.dtype)))


def ddim_timesteps(num_inference_steps: int, num_train_steps: int = 100) -> np.ndarray:
    """[(n-1) r, ..., r, 0] with r = T // n (diffusers' 'leading' spacing, steps_offset 0); int32 `[n]`."""
    n = V.check_int("num_inference_steps", num_inference_steps, min_value=1, max_value=num_train_steps)
    ratio = num_train_steps // n
    return (np.arange(n, dtype=np.int64) * ratio)[::-1].astype(np.int32)


def predict_x0(sched: Schedule, x_t, eps, t, clip: float | None):
    """x0 = (x_t - sqrt(1 - ab_t) eps) / sqrt(ab_t), optionally clipped to [-clip, clip]; t int `[]`."""
    ab = sched.alphas_cumprod[t]
    x0 = (x_t - jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(ab)
    return x0 if clip is None else jnp.clip(x0, -clip, clip)


def ddpm_posterior(sched: Schedule, x0, x_t, t):
    """q(x_{t-1} | x_t, x0): (mean, variance) with fixed_small variance; at t = 0 ab_prev = 1 (variance 0)."""
    ab = sched.alphas_cumprod[t]
    ab_prev = jnp.where(t > 0, sched.alphas_cumprod[jnp.maximum(t - 1, 0)], 1.0)
    beta = sched.betas[t]
    mean = (jnp.sqrt(ab_prev) * beta / (1.0 - ab)) * x0 + (jnp.sqrt(sched.alphas[t]) * (1.0 - ab_prev) / (1.0 - ab)) * x_t
    var = (1.0 - ab_prev) / (1.0 - ab) * beta
    return mean, var


def ddpm_step(sched: Schedule, x_t, eps, t, noise, clip: float | None = 1.0):
    """One DDPM ancestral step x_t -> x_{t-1} (noise added only for t > 0; diffusers clamps var at 1e-20)."""
    mean, var = ddpm_posterior(sched, predict_x0(sched, x_t, eps, t, clip), x_t, t)
    return mean + jnp.where(t > 0, jnp.sqrt(jnp.maximum(var, 1e-20)), 0.0) * noise


def ddim_step(sched: Schedule, x_t, eps, t, t_prev, clip: float | None = 1.0):
    """Deterministic DDIM (eta 0): x <- sqrt(ab_prev) x0 + sqrt(1 - ab_prev) eps; ab_prev = 1 for t_prev < 0."""
    x0 = predict_x0(sched, x_t, eps, t, clip)
    ab_prev = jnp.where(t_prev >= 0, sched.alphas_cumprod[jnp.maximum(t_prev, 0)], 1.0)
    return jnp.sqrt(ab_prev) * x0 + jnp.sqrt(1.0 - ab_prev) * eps


def q_sample(sched: Schedule, a, noise, t):
    """x_t = sqrt(ab_t) a + sqrt(1 - ab_t) e; a, noise `[B, H, Da]`, t int `[B]`."""
    ab = sched.alphas_cumprod[t][:, None, None]
    return jnp.sqrt(ab) * a + jnp.sqrt(1.0 - ab) * noise


# --------------------------------------------------------------------------------------------- policy
@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """DP settings (defaults: DP's state-based runs; 16 DDIM steps is the paper's robot setting).

    horizon, n_obs_steps: chunk length H (divisible by 2**(levels-1)) and observation history.
    num_train_steps: DDPM steps T (100).
    sampler: 'ddim' (n = num_inference_steps NFE) or 'ddpm' (T NFE).
    num_inference_steps: DDIM steps n in [1, T].
    clip_sample: clip the predicted x0 to [-clip_value, clip_value] while sampling (DP: True, 1.0).
    network: the encoder + U-Net settings.
    """

    horizon: int = 16
    n_obs_steps: int = 2
    num_train_steps: int = 100
    sampler: str = "ddim"
    num_inference_steps: int = 16
    clip_sample: bool = True
    clip_value: float = 1.0
    network: NetworkConfig = NetworkConfig()

    def __post_init__(self):
        check_network("DiffusionConfig", self.network, self.horizon)
        V.check_int("DiffusionConfig.n_obs_steps", self.n_obs_steps, min_value=1)
        V.check_int("DiffusionConfig.num_train_steps", self.num_train_steps, min_value=2)
        if self.sampler not in SAMPLERS:
            raise ValueError(f"DiffusionConfig.sampler must be one of {SAMPLERS}; got {self.sampler!r}")
        V.check_int("DiffusionConfig.num_inference_steps", self.num_inference_steps, min_value=1,
                    max_value=self.num_train_steps)
        V.check_float("DiffusionConfig.clip_value", self.clip_value, low=0.0, low_inclusive=False)

    @property
    def nfe(self) -> int:
        return self.num_train_steps if self.sampler == "ddpm" else self.num_inference_steps


def make(cfg: DiffusionConfig, obs_spec: Any, action_dim: int) -> Policy:
    """DP behind the common surface. sample_fn(params, obs, key, *, sampler=None, num_steps=None)
    overrides the config's sampler / DDIM steps for one call (policy.nfe stays the config's)."""
    if not isinstance(cfg, DiffusionConfig):
        raise ValueError(f"cfg must be a DiffusionConfig; got {type(cfg).__name__}")
    spec = normalize_obs_spec(obs_spec)
    da = V.check_int("action_dim", action_dim, min_value=1)
    net = make_backbone(cfg.network, spec, cfg.n_obs_steps, da)
    sched = make_schedule(cfg.num_train_steps)
    h, T = cfg.horizon, cfg.num_train_steps
    clip = cfg.clip_value if cfg.clip_sample else None

    def loss_fn(params, batch, key):
        a = jnp.asarray(batch["actions"], jnp.float32)
        k_t, k_e = jax.random.split(key)
        t = jax.random.randint(k_t, (a.shape[0],), 0, T)
        noise = jax.random.normal(k_e, a.shape, a.dtype)
        eps = net.apply(params, net.encode(params, batch["obs"]), q_sample(sched, a, noise, t), t.astype(jnp.float32))
        loss = jnp.mean(jnp.square(eps - noise))
        return loss, {"eps_mse": loss}

    def sample_fn(params, obs, key, *, sampler: str | None = None, num_steps: int | None = None):
        """actions `[B, H, Da]` from x_T ~ N(0, I) by DDPM (T steps) or DDIM (n steps)."""
        sampler = cfg.sampler if sampler is None else sampler
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}; got {sampler!r}")
        b = batch_size(obs)
        cond = net.encode(params, obs)
        k0, k_loop = jax.random.split(key)
        x = jax.random.normal(k0, (b, h, da), jnp.float32)
        if sampler == "ddpm":
            def body(i, x):
                t = T - 1 - i
                eps = net.apply(params, cond, x, jnp.full((b,), t, jnp.float32))
                return ddpm_step(sched, x, eps, t, jax.random.normal(jax.random.fold_in(k_loop, i), x.shape), clip)

            return jax.lax.fori_loop(0, T, body, x)
        n = cfg.num_inference_steps if num_steps is None else num_steps
        ts = jnp.asarray(ddim_timesteps(n, T))
        ratio = T // n

        def body(i, x):
            t = ts[i]
            eps = net.apply(params, cond, x, jnp.full((b,), t, jnp.float32))
            return ddim_step(sched, x, eps, t, t - ratio, clip)

        return jax.lax.fori_loop(0, n, body, x)

    return Policy(
        name=f"dp-{cfg.sampler}{cfg.nfe}",
        cfg=cfg,
        obs_spec=spec,
        action_dim=da,
        horizon=h,
        n_obs_steps=cfg.n_obs_steps,
        nfe=cfg.nfe,
        init_fn=net.init,
        loss_fn=loss_fn,
        sample_fn=sample_fn,
        encoder_cfg=net.enc_cfg,
        extras={"backbone": net, "schedule": sched},
    )
