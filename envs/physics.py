"""The physics half of one control step, shared by every MJX env: the backend (MJX's JAX or Warp
implementation: `resolve_impl`, `put_model`, `make_data`), and the substep loop that ramps the actuator
set-points over the substeps and calls `mjx.step` once per substep.

Backends (`GripperTaskConfig.impl`): 'jax' is MJX's JAX implementation (differentiable, any device);
'warp' is MuJoCo Warp through MJX (mujoco-mjx 3.17's `impl='warp'`, needs the `warp` extra:
`pip install 'secd-jax[warp]'`), which also collides cylinders with boxes and honours geom
`surfacevel`; 'auto' is warp on a GPU and jax otherwise. Warp data is batched by `jax.vmap` like JAX
data, but its contact buffer is one array shared by all worlds of a batch (`naconmax` contacts in
total), so a batch larger than the buffer drops contacts: `buffers_overflowed` tells.

It lives apart from `envs.base` so that importing the env API (`import envs`, `envs.render`) does not
import MuJoCo: `envs.render` must set `MUJOCO_GL` before MuJoCo is first imported.
"""

from __future__ import annotations

import importlib.util
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs import gripper, lapack_guard

# MJX's batched Cholesky factorisations deadlock XLA:CPU's thread pool on jaxlib < 0.11.1 (see
# envs/lapack_guard.py); every MJX env imports this module before it traces a step.
lapack_guard.install()

WARP_INSTALL_HINT = "pip install 'secd-jax[warp]'"


def warp_available() -> bool:
    """True when warp-lang (MuJoCo Warp's kernel compiler) can be imported."""
    return importlib.util.find_spec("warp") is not None


def resolve_impl(impl: str) -> str:
    """A config's `impl` ('jax' | 'warp' | 'auto') -> the backend to build ('jax' | 'warp').

    'auto' is 'warp' when JAX's default backend is a GPU and 'jax' otherwise (on a CPU the JAX backend
    is the faster one). Raises ValueError for an unknown name and ImportError, naming the extra to
    install, when warp is asked for (or chosen by 'auto') but warp-lang is not installed.
    """
    from envs.base import IMPLS

    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {', '.join(IMPLS)}; got {impl!r}")
    if impl == "auto":
        impl = "warp" if jax.default_backend() == "gpu" else "jax"
    if impl == "warp" and not warp_available():
        raise ImportError(f"impl='warp' needs warp-lang, which is not installed: {WARP_INSTALL_HINT} "
                          "(or choose impl='jax')")
    return impl


def put_model(mj_model: mujoco.MjModel, impl: str) -> Any:
    """The MJX model of `mj_model` for a resolved backend ('jax' | 'warp')."""
    return mjx.put_model(mj_model, impl=impl)


def make_data(mj_model: mujoco.MjModel, mjx_model: Any, impl: str, naconmax: int, njmax: int) -> Any:
    """Fresh mjx.Data (one world; vmap the caller for a batch) for a resolved backend.

    jax: `mjx.make_data(mjx_model)`, as before the Warp backend existed. warp: built from the C model
    with a contact buffer of `naconmax` contacts shared by all worlds of a batch and `njmax`
    constraint rows per world."""
    if impl == "jax":
        return mjx.make_data(mjx_model)
    return mjx.make_data(mj_model, impl="warp", naconmax=naconmax, njmax=njmax)


def buffers_overflowed(data: Any) -> jax.Array:
    """Warp data: True when the last step found more contacts than the shared contact buffer holds (all
    worlds of the batch together: `naconmax`) or more constraint rows than a world's `njmax`, i.e. Warp
    dropped some (it does so silently). JAX data: always False (MJX-JAX pads every candidate pair to a
    static contact list). Inside vmap this is per world, but the contact count is the batch's."""
    if data.impl != mjx.Impl.WARP:
        return jnp.array(False)
    impl = data._impl
    return (jnp.max(impl.nacon) > impl.naconmax) | (jnp.max(impl.nefc) > impl.njmax)


def substep_ramp(mjx_model: Any, data: Any, prev_ctrl: jax.Array, target_ctrl: jax.Array, n_substeps: int,
                 before_step: Callable[[Any], Any] | None = None) -> Any:
    """Advance `data` by one control step: `n_substeps` calls of `mjx.step` (one `lax.scan`).

    mjx_model: mjx.Model; data: mjx.Data (unbatched; vmap the caller for a batch).
    prev_ctrl [nu]: the actuator set-points the previous control step ended on.
    target_ctrl [nu]: the set-points this control step commands.
    n_substeps: static int, ctrl_dt / sim_dt (`GripperTaskConfig.n_substeps`).
    before_step(data) -> data: optional env-specific hook run every substep after `data.ctrl` is set and
        before `mjx.step` (the conveyor writes its emulated belt forces to `xfrc_applied` there). It
        sees the substep's state, so forces that depend on it are recomputed each substep.
    Returns the mjx.Data after the last substep; its `ctrl` is the last substep's set-point (the target).

    Substep i (0-based) runs under `gripper.interpolated_ctrl(prev, target, i, n)` = prev + (target -
    prev) (i + 1) / n: a linear ramp that reaches the target at the last substep. The ramp exists
    because the actuators are stiff position servos: setting the whole control step's change at the
    first substep is a step change of the set-point, which jerks the hand and shakes a held cup loose.
    """

    def substep(d, i):
        d = d.replace(ctrl=gripper.interpolated_ctrl(prev_ctrl, target_ctrl, i, n_substeps))
        if before_step is not None:
            d = before_step(d)
        return mjx.step(mjx_model, d), None

    data, _ = jax.lax.scan(substep, data, jnp.arange(n_substeps, dtype=jnp.float32))
    return data
