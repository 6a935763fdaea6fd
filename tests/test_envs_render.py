"""Headless rendering of a demo file to mp4 + contact sheet through the CLI (software EGL on CPU), and the
renderer's refusals (no GL backend, frames larger than the model's offscreen buffer)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from test_envs_demos import cup_place_demos  # noqa: F401  (shared module fixture: one generated file)

def test_make_renderer_names_the_missing_backend_and_does_not_retry(monkeypatch):
    import mujoco

    from envs import render

    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    monkeypatch.setattr(render, "_GL_FAILURE", [])
    with pytest.raises(ValueError, match="exceed the model's offscreen buffer 640x480"):
        render.make_renderer(model, 1000, 480)
    assert render._GL_FAILURE == []  # a size error is not a GL failure: later renders still try
    made = []

    def no_context(*args):
        made.append(args)
        raise RuntimeError("gladLoadGL error")

    monkeypatch.setattr(mujoco, "Renderer", no_context)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    with pytest.raises(render.NoGLBackend, match=r"no OpenGL context for MUJOCO_GL=osmesa: RuntimeError: gladLoadGL "
                                                 r"error; headless rendering needs MUJOCO_GL=egl \(libegl1"):
        render.make_renderer(model, 32, 24)
    # MuJoCo aborts the process on a context made after a failed one: the next call raises at once
    with pytest.raises(render.NoGLBackend, match="failed earlier in this process"):
        render.make_renderer(model, 32, 24)
    assert len(made) == 1


@pytest.mark.mjx
@pytest.mark.slow
def test_render_cli_mp4_and_contact_sheet(cup_place_demos, gl_backend, tmp_path):  # noqa: F811
    backend = gl_backend
    if backend is None:
        pytest.skip("no headless GL backend: install libegl1 + libgl1-mesa-dri (egl) or libosmesa6 (osmesa)")
    _, eps, _, path = cup_place_demos
    out, sheet = tmp_path / "ep.mp4", tmp_path / "ep.png"
    env = dict(os.environ, MUJOCO_GL=backend)
    cmd = [sys.executable, "-m", "envs.render", "--demos", str(path), "--episode", "1", "--out", str(out),
           "--sheet", str(sheet), "--stride", "3", "--width", "160", "--height", "120"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=os.getcwd())
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["frames"] == -(-len(eps[1]["actions"]) // 3)
    assert out.stat().st_size > 1000
    import imageio.v2 as imageio

    img = imageio.imread(sheet)
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 120 and img.shape[1] > 4 * 160
    assert np.asarray(img).std() > 5  # not a blank image
    frames = imageio.mimread(out)
    assert len(frames) == info["frames"] and frames[0].shape[:2] == (120, 160)
