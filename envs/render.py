"""Headless rendering of episodes (from the simulator or an HDF5 demo file) to mp4 and contact sheets.

    secd-render --demos data/x.hdf5 --episode 0 --out out.mp4 [--sheet out.png]
    secd-render --task conveyor_cup --seed 3 --out out.mp4     # simulate one expert episode first

Frames replay the stored states on one CPU MjData: write qpos (and mocap_pos), `mj_forward` (cameras
and geoms are wrong without it), `mujoco.Renderer.update_scene/render`. The GL backend comes from
MUJOCO_GL, which MuJoCo reads when it is first imported; `main()` defaults it to "egl" (software EGL
through Mesa works on CPU machines: libegl1 + libgl1-mesa-dri; "osmesa" needs libosmesa6). This module
imports mujoco lazily so that default can still take effect. `default_gl()` is that choice for the
command line and for the RoboMimic workers (envs.robomimic.runner), which render robosuite's scene
while they step it.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def gl_backend() -> str:
    return os.environ.get("MUJOCO_GL", "")


def default_gl() -> None:
    """Headless OpenGL for videos: MUJOCO_GL=egl unless the user chose a backend or no libEGL exists.

    mujoco reads MUJOCO_GL when it is first imported and imports its EGL bindings then, so the choice is
    made before any env is built; on a machine without libEGL the variable is left alone (`import
    mujoco` would fail with egl), and runs finish without videos, saying why.
    """
    import ctypes.util

    if "MUJOCO_GL" not in os.environ and ctypes.util.find_library("EGL"):
        os.environ["MUJOCO_GL"] = "egl"


class NoGLBackend(RuntimeError):
    """No OpenGL context could be made for rendering; the message names MUJOCO_GL's backend and what
    a headless machine needs installed."""


_GL_FAILURE: list[str] = []  # MuJoCo aborts the whole process on a render context created after a failed one


def make_renderer(mj_model, width: int, height: int):
    """A mujoco.Renderer of `mj_model`; NoGLBackend when no GL context can be made (remembered: a later
    call raises at once instead of letting MuJoCo abort the process on a second context)."""
    import mujoco

    if _GL_FAILURE:
        raise NoGLBackend(f"rendering failed earlier in this process ({_GL_FAILURE[0]}); not retried")
    off = mj_model.vis.global_
    if width > off.offwidth or height > off.offheight:  # mujoco.Renderer's own check, before any GL work
        raise ValueError(f"{width}x{height} frames exceed the model's offscreen buffer {off.offwidth}x{off.offheight}")
    try:
        return mujoco.Renderer(mj_model, height, width)
    except Exception as exc:
        backend = gl_backend() or "unset (glfw, which needs a display)"
        msg = (f"no OpenGL context for MUJOCO_GL={backend}: {type(exc).__name__}: {exc}".splitlines()[0]
               + "; headless rendering needs MUJOCO_GL=egl (libegl1 + libgl1-mesa-dri) or MUJOCO_GL=osmesa "
               "(libosmesa6), set before mujoco is first imported")
        _GL_FAILURE.append(msg)
        raise NoGLBackend(msg) from exc


def render_frame(renderer, data, camera: str) -> np.ndarray:
    """[H, W, 3] uint8 of MjData `data` seen from `camera`. Reads the kinematics `data` holds (a stepped
    simulation's are current; `render_states` forwards each written state first) and changes nothing."""
    renderer.update_scene(data, camera=camera)
    return renderer.render().copy()


def render_states(mj_model, states: np.ndarray, layout: dict, *, width: int = 320, height: int = 240,
                  camera: str = "overview", stride: int = 1) -> np.ndarray:
    """states [T, S] = concat(qpos, qvel, mocap_pos) -> frames [T', H, W, 3] uint8 (every `stride`-th)."""
    import mujoco

    nq, nv, nm = layout["qpos"], layout["qvel"], layout["mocap_pos"]
    states = np.asarray(states)
    if states.ndim != 2 or states.shape[1] != nq + nv + nm:
        raise ValueError(f"states must have shape [T, {nq + nv + nm}] (qpos, qvel, mocap_pos); got {list(states.shape)}")
    data = mujoco.MjData(mj_model)
    frames = []
    renderer = make_renderer(mj_model, width, height)
    try:
        for s in states[::stride]:
            data.qpos[:] = s[:nq]
            data.qvel[:] = s[nq:nq + nv]
            if nm:
                data.mocap_pos[:] = s[nq + nv:].reshape(-1, 3)
            mujoco.mj_forward(mj_model, data)
            frames.append(render_frame(renderer, data, camera))
    finally:
        renderer.close()
    return np.stack(frames)


def write_mp4(frames: np.ndarray, path: str, fps: float = 20.0) -> None:
    import imageio.v2 as imageio

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as w:
        for f in frames:
            w.append_data(f)


def contact_sheet(frames: np.ndarray, n: int = 8, cols: int = 4, pad: int = 4) -> np.ndarray:
    """n evenly spaced frames tiled into one image [rows*H, cols*W, 3] uint8 (white padding)."""
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    sel = frames[idx]
    rows = -(-len(sel) // cols)
    h, w = sel.shape[1:3]
    sheet = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for i, f in enumerate(sel):
        r, c = divmod(i, cols)
        sheet[pad + r * (h + pad):pad + r * (h + pad) + h, pad + c * (w + pad):pad + c * (w + pad) + w] = f
    return sheet


def write_png(image: np.ndarray, path: str) -> None:
    import imageio.v2 as imageio

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    imageio.imwrite(path, image)


def env_from_args(meta: dict):
    """Rebuild the env a demo file was written from (its env_args)."""
    import envs

    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in meta.get("env_kwargs", {}).items()}
    return envs.make(meta["env_name"], **kwargs)


def render_demo(path: str, episode: int, **kw) -> tuple[np.ndarray, float]:
    """Frames of episode `episode` of a demo file, and its control rate (fps for the video)."""
    from secd_jax.data.episodes import read_robomimic_hdf5

    f = read_robomimic_hdf5(path)
    if not 0 <= episode < len(f["demos"]):
        raise ValueError(f"episode must lie in [0, {len(f['demos']) - 1}]; got {episode}")
    meta = f["env_args"]
    states = f["demos"][episode]["states"]
    if states is None:
        raise ValueError(f"{path}: demo {episode} records no simulator states (written with `secd demos --no-states`?); "
                         "rendering replays the states, so regenerate the file without --no-states")
    env = env_from_args(meta)
    frames = render_states(env.mj_model, states, meta["state_layout"], **kw)
    return frames, float(meta.get("control_hz", 20.0))


def simulate_episode(name: str, seed: int, noise: float = 1.0, **overrides) -> tuple[object, np.ndarray]:
    """One expert episode in the simulator -> (env, states [T, S]) (batch 1, chunked compiled rollout)."""
    from envs.demos import generate

    import envs

    env = envs.make(name, **overrides)
    eps, _ = generate(env, 1, batch=1, seed=seed, noise=noise, max_batches=1, progress=False)
    if not eps:
        raise RuntimeError(f"the expert did not solve {name} with seed {seed}; try another seed")
    return env, eps[0]["states"]


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(prog="secd-render", description="Render an episode to mp4 and/or a contact-sheet PNG.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--demos", help="HDF5 demo file (RoboMimic layout)")
    src.add_argument("--task", help="simulate one expert episode of this env instead")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="mp4 path")
    p.add_argument("--sheet", help="contact-sheet PNG path")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--camera", default="overview")
    p.add_argument("--stride", type=int, default=1, help="render every n-th step")
    a = p.parse_args(argv)
    if not (a.out or a.sheet):
        p.error("give --out and/or --sheet")
    kw = dict(width=a.width, height=a.height, camera=a.camera, stride=a.stride)
    if a.demos:
        frames, fps = render_demo(a.demos, a.episode, **kw)
    else:
        from envs.demos import env_args

        env, states = simulate_episode(a.task, a.seed)
        meta = env_args(env)
        frames = render_states(env.mj_model, states, meta["state_layout"], **kw)
        fps = meta["control_hz"]
    if a.out:
        write_mp4(frames, a.out, fps=fps / a.stride)
    if a.sheet:
        write_png(contact_sheet(frames), a.sheet)
    print(json.dumps({"frames": int(len(frames)), "out": a.out, "sheet": a.sheet, "gl": gl_backend()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
