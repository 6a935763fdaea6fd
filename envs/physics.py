"""The physics half of one control step, shared by every MJX env: ramp the actuator set-points over the
substeps and call `mjx.step` once per substep.

It lives apart from `envs.base` so that importing the env API (`import envs`, `envs.render`) does not
import MuJoCo: `envs.render` must set `MUJOCO_GL` before MuJoCo is first imported.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs import gripper, lapack_guard

# MJX's batched Cholesky factorisations deadlock XLA:CPU's thread pool on jaxlib < 0.11.1 (see
# envs/lapack_guard.py); every MJX env imports this module before it traces a step.
lapack_guard.install()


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
