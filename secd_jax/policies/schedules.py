"""DDPM / DDIM noise-schedule math: DP's squaredcos_cap_v2 betas, forward noising, posterior and sampler steps.

Used by Diffusion Policy (`secd_jax.policies.diffusion`) and reused by OneDP (`secd_jax.policies.onedp`).
A `Schedule` holds betas, alphas = 1 - betas and alphas_cumprod (ab), each `[T]` for T train steps;
actions / noise are `[B, H, Da]`, timesteps are integers (`[B]` for q_sample, scalars for the steps).

Conventions follow diffusers' DDPMScheduler / DDIMScheduler as configured by DP (steps_offset 0,
set_alpha_to_one True, clip_sample True): betas are computed in float64 and stored in float32 like
diffusers does; alphas_cumprod is the float32 cumulative product.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import _validate as V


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
