"""MJX environments for the single-arm tasks: registry and public API.

    env = envs.make("conveyor_cup", belt_speed=0.2, episode_length=300)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state = jax.jit(env.step)(state, action)          # action [10]
    expert = envs.experts.make_expert(env)            # expert(state, key) -> action [10]

`make` returns one shared instance per (name, config) so every caller in a process reuses the same
compiled functions (MJX programs take tens of seconds to compile on a CPU).
"""

from __future__ import annotations

import dataclasses
import functools

from envs.base import (ACTION_SIZE, Env, State, batch_reset, jit_reset, jit_step,
                        rollout_fn, select_state)

_REGISTRY = {
    "conveyor_cup": ("envs.conveyor_cup", "ConveyorCup"),
    "cup_place": ("envs.cup_place", "CupPlace"),
}


def registered() -> tuple[str, ...]:
    """Names accepted by `make`."""
    return tuple(_REGISTRY)


def _module(name: str):
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; registered: {', '.join(_REGISTRY)}")
    import importlib

    mod_name, cls_name = _REGISTRY[name]
    mod = importlib.import_module(mod_name)
    return mod, getattr(mod, cls_name)


def default_config(name: str):
    """The frozen default config of env `name`."""
    mod, _ = _module(name)
    return mod.default_config()


def make_config(name: str, **overrides):
    """default_config(name) with fields replaced; unknown fields and bad values raise ValueError."""
    cfg = default_config(name)
    fields = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown config field(s) {unknown} for {name!r}; fields: {sorted(fields)}")
    return dataclasses.replace(cfg, **overrides)


def make(name: str, **overrides) -> Env:
    """Build (or fetch the shared instance of) env `name` with config overrides."""
    return _make_cached(name, make_config(name, **overrides))


@functools.lru_cache(maxsize=None)
def _make_cached(name: str, config) -> Env:
    _, cls = _module(name)
    return cls(config)


__all__ = [
    "ACTION_SIZE",
    "Env",
    "State",
    "batch_reset",
    "jit_reset",
    "jit_step",
    "select_state",
    "default_config",
    "make",
    "make_config",
    "registered",
    "rollout_fn",
]
