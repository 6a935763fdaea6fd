"""A small conditional task with bimodal, time-warped expert chunks (for learning tests and demos).

Observation o = (p, 0) repeated over the 2 history steps, p ~ U[-1, 1]. The expert picks one of two
2-D paths uniformly at random (mode m: an upper or a lower arc from (-1, 0) to (1, 0)) and traverses
it with an observation-dependent speed profile: progress u(tau) = tau^gamma(p) over the chunk's
normalised time tau_h = h/(H-1), gamma = 2^p in [1/2, 2] (early-fast for p < 0, late-fast for p > 0).

    a_h = (2 u_h - 1, (1 - 2m) * A * sin(pi u_h))

Everything is in the normalised space already. `progress` (the true u_h) lets a test compare a
policy's predicted clock with the speed profile; `mode` lets it measure mode coverage.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

AMPLITUDE = 0.9


def sample(key: jax.Array, batch_size: int, horizon: int = 16, n_obs_steps: int = 2) -> dict[str, jax.Array]:
    """{'obs' [B, n_obs, 2], 'actions' [B, H, 2], 'mode' [B] int32, 'progress' [B, H], 'p' [B]}."""
    k_p, k_m = jax.random.split(key)
    p = jax.random.uniform(k_p, (batch_size,), minval=-1.0, maxval=1.0)
    mode = jax.random.bernoulli(k_m, 0.5, (batch_size,)).astype(jnp.int32)
    tau = jnp.arange(horizon, dtype=jnp.float32) / (horizon - 1)
    gamma = jnp.exp2(p)[:, None]
    u = tau[None, :] ** gamma  # [B, H]
    sign = (1 - 2 * mode).astype(jnp.float32)[:, None]
    actions = jnp.stack([2.0 * u - 1.0, sign * AMPLITUDE * jnp.sin(jnp.pi * u)], axis=-1)
    obs = jnp.stack([p, jnp.zeros_like(p)], axis=-1)
    obs = jnp.broadcast_to(obs[:, None, :], (batch_size, n_obs_steps, 2))
    return {"obs": obs, "actions": actions, "mode": mode, "progress": u, "p": p}


def classify_mode(actions: jax.Array) -> jax.Array:
    """Mode of each chunk `[B, H, 2]` from the sign of its mean lateral coordinate: 0 upper, 1 lower."""
    return (jnp.mean(actions[..., 1], axis=-1) < 0).astype(jnp.int32)


def sampler(batch_size: int, horizon: int = 16):
    """A trainer sampler `(data, key) -> batch` drawing fresh expert chunks on the device."""

    def draw(_data, key):
        b = sample(key, batch_size, horizon)
        return {"obs": b["obs"], "actions": b["actions"]}

    return draw
