"""DDPM / DDIM schedule math (secd_jax.policies.schedules): squaredcos_cap_v2 values against diffusers'
numbers, DDIM timesteps, the DDPM posterior against the float64 Gaussian product, DDPM / DDIM steps."""

import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax.policies import schedules


def test_squaredcos_cap_v2_check_values():
    sched = schedules.make_schedule(100)  # float32, as diffusers stores it
    assert abs(float(sched.betas[0]) - 0.000631) < 5e-7
    assert abs(float(sched.alphas_cumprod[50]) - 0.478265) < 1e-6
    assert float(sched.betas[99]) == pytest.approx(0.999, abs=1e-7)
    b64 = schedules.squaredcos_cap_v2_betas(100)
    assert round(b64[0], 6) == 0.000631 and round(np.cumprod(1 - b64)[50], 6) == 0.478265 and b64[99] == 0.999
    assert np.all(np.diff(b64) > 0)


@pytest.mark.parametrize(
    "n, expected",
    [(1, [0]), (2, [50, 0]), (10, [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]),
     (16, [90, 84, 78, 72, 66, 60, 54, 48, 42, 36, 30, 24, 18, 12, 6, 0])],
)
def test_ddim_timesteps(n, expected):
    np.testing.assert_array_equal(schedules.ddim_timesteps(n, 100), expected)


def test_ddpm_posterior_matches_float64_gaussian_product(x64):
    """mu, var of q(x_{t-1} | x_t, x0) from the product of q(x_t | x_{t-1}) and q(x_{t-1} | x0), by hand."""
    sched = schedules.make_schedule(100, jnp.float64)
    betas = schedules.squaredcos_cap_v2_betas(100)
    ab = np.cumprod(1.0 - betas)
    rng = np.random.default_rng(0)
    x0, xt = rng.normal(size=(2, 4, 16, 2))
    for t in (1, 2, 37, 65, 98, 99):
        ab_prev, a_t, b_t = ab[t - 1], 1.0 - betas[t], betas[t]
        precision = 1.0 / (1.0 - ab_prev) + a_t / b_t
        mean = (np.sqrt(ab_prev) * x0 / (1.0 - ab_prev) + np.sqrt(a_t) * xt / b_t) / precision
        mu, var = schedules.ddpm_posterior(sched, jnp.asarray(x0), jnp.asarray(xt), t)
        np.testing.assert_allclose(np.asarray(mu), mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(float(var), 1.0 / precision, rtol=1e-12)
    mu0, var0 = schedules.ddpm_posterior(sched, jnp.asarray(x0), jnp.asarray(xt), 0)
    np.testing.assert_allclose(np.asarray(mu0), x0, rtol=1e-12)  # ab_prev = 1: the mean is x0, no noise
    assert float(var0) == 0.0


def test_ddpm_and_ddim_steps(x64):
    sched = schedules.make_schedule(100, jnp.float64)
    x, eps = jnp.full((1, 4, 2), 3.0), jnp.zeros((1, 4, 2))
    # x0 = x / sqrt(ab) is clipped to 1; DDIM to t_prev < 0 returns the clipped x0 itself
    np.testing.assert_allclose(schedules.ddim_step(sched, x, eps, 10, -10), 1.0)
    np.testing.assert_allclose(schedules.ddim_step(sched, x, eps, 10, -10, clip=None), 3.0 / np.sqrt(sched.alphas_cumprod[10]))
    noise = jnp.ones_like(x)
    at0 = schedules.ddpm_step(sched, x, eps, 0, noise)
    np.testing.assert_allclose(at0, 1.0)  # no noise at t = 0
    mu, var = schedules.ddpm_posterior(sched, jnp.ones_like(x), x, 50)
    np.testing.assert_allclose(schedules.ddpm_step(sched, x, eps, 50, noise), mu + jnp.sqrt(var))
