"""What a run shows rather than tells: rendered episodes (MP4 + contact-sheet PNG) and the plot of the
predicted execution clock phi(u) of every chunk planned in one episode. MJX envs and RoboMimic tasks
share it: the one switch is where frames come from (see episode_media).

    episode_media(cfg, env, planner, params, run_dir) -> {'clock_plot', 'videos', ['video_error']}
    plot_clock(phi [chunks, H], length, n_execute, path) -> path
"""

from __future__ import annotations

import dataclasses

import pathlib
from typing import Any

import jax
import numpy as np

from secd_jax import evaluate


# Video frame size; the camera is the env's `video_camera` (RoboMimic: agentview) or the MJX scenes' overview.
WIDTH, HEIGHT = 320, 240


def episode_media(cfg, env, planner, params, run_dir: pathlib.Path, render_videos: bool = True,
                  rollouts: dict | None = None) -> dict[str, Any]:
    """Videos + contact sheets of the first `cfg.run.videos` episodes and the clock plot of episode 0.

    Files: run_dir/videos/episode_<i>_<success|failure>.mp4 and .png (the contact sheet), one frame per
    executed control step. An MJX rollout records its states and they are rendered here
    (`envs.render.render_states`); a host-simulated env (RoboMimic) renders in its workers while it
    steps (`evaluate.make_rollout(record_frames=...)`): robosuite's per-episode model leaves no states
    to replay. Returns {'clock_plot': path (methods with a clock), 'videos': [paths], 'video_error': why
    none were rendered (no GL backend on this machine), when so}; the run's results never depend on
    rendering. render_videos=False: the clock plot alone (after a failed render of another model).
    rollouts: a dict the caller keeps between calls for models of the same env, planner and config (a
    sweep's values): the compiled rollouts are built once and reused."""
    from envs import render

    n = cfg.run.videos
    vcfg = dataclasses.replace(cfg.eval, num_episodes=n)  # the run's delay (or latency), episodes and seeds
    keys = evaluate.episode_keys(vcfg)
    host = evaluate.host_simulated(env)
    camera = getattr(env, "video_camera", "overview")
    out: dict[str, Any] = {}
    rollouts = {} if rollouts is None else rollouts
    try:
        if not render_videos:
            raise render.NoGLBackend("videos not rendered (render_videos=False)")
        if "recording" not in rollouts:
            rollouts["recording"] = evaluate.make_rollout(env, planner, vcfg, record_qpos=not host,
                                                          record_frames=(WIDTH, HEIGHT, camera) if host else None)
        res = jax.device_get(rollouts["recording"](params, keys))
    except render.NoGLBackend as exc:  # the workers could not render: the clock plot still comes from a plain run
        out["video_error"] = str(exc)
        if "plain" not in rollouts:
            rollouts["plain"] = evaluate.make_rollout(env, planner, vcfg)
        res = jax.device_get(rollouts["plain"](params, keys))
    if "phi" in res:  # methods with an execution clock
        out["clock_plot"] = str(plot_clock(res["phi"][0], res["length"][0], cfg.eval.n_execute, run_dir / "clock.png"))
    videos = []
    if "video_error" not in out:
        try:
            for i in range(n):
                if host:
                    frames = res["frames"][i]
                else:
                    m = env.mj_model
                    layout = {"qpos": int(m.nq), "qvel": int(m.nv), "mocap_pos": int(3 * m.nmocap)}
                    frames = render.render_states(m, res["states"][i][: int(res["length"][i])], layout, width=WIDTH,
                                                  height=HEIGHT, camera=camera)
                path = run_dir / "videos" / f"episode_{i}_{'success' if res['success'][i] else 'failure'}.mp4"
                render.write_mp4(frames, str(path), fps=1.0 / env.config.ctrl_dt)
                render.write_png(render.contact_sheet(frames), str(path.with_suffix(".png")))
                videos.append(str(path))
        except Exception as exc:  # no GL backend on this machine: keep the run's results, say why
            out["video_error"] = f"{type(exc).__name__}: {exc} (set MUJOCO_GL=egl or osmesa)"
    out["videos"] = videos
    return out


def plot_clock(phi: np.ndarray, length: int, n_execute: int, path: pathlib.Path) -> pathlib.Path:
    """phi(u) against u for every chunk planned in one episode (colour = time of the plan)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phi = np.asarray(phi)
    chunks = max(1, -(-int(length) // n_execute))
    phi = phi[:chunks]
    u = np.linspace(0, 1, phi.shape[-1])
    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    cmap = plt.get_cmap("viridis")
    for i, p in enumerate(phi):
        ax.plot(u, p, color=cmap(i / max(1, len(phi) - 1)), lw=1.2, alpha=0.9)
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="uniform clock")
    ax.set_xlabel("u = h / (H - 1)")
    ax.set_ylabel("predicted clock  phi(u)")
    ax.set_title(f"execution clock over one episode ({len(phi)} chunks)")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, len(phi) * n_execute))
    fig.colorbar(sm, ax=ax, label="control step of the plan")
    ax.legend(loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
