"""Shared test set-up: a persistent XLA compilation cache (JAX/MJX compile slowly on 2 CPU cores)."""

from __future__ import annotations

import importlib.util
import os
import pathlib

# Set before jax is imported anywhere so every compiled function of the suite is cached on disk.
_CACHE = pathlib.Path(os.environ.get("SECD_TEST_CACHE", pathlib.Path(__file__).resolve().parent.parent / ".cache" / "jax"))
_CACHE.mkdir(parents=True, exist_ok=True)

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import pytest  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parent / "data"  # vendored test data (golden values and their provenance)

# The physics backends of the MJX envs (envs/physics.py). Warp tests skip when warp-lang (the `warp`
# extra) is not installed; found without importing it, so collection stays cheap.
requires_warp = pytest.mark.skipif(importlib.util.find_spec("warp") is None,
                                   reason="warp-lang not installed: pip install 'secd-jax[warp]'")
BACKENDS = [pytest.param("jax", id="jax"), pytest.param("warp", id="warp", marks=requires_warp)]
# The scene each backend is tested on: the defaults under jax; under warp the conveyor's surfacevel belt
# (true cylinders on a real belt box), the configuration the JAX backend cannot build.
BACKEND_OVERRIDES = {
    "jax": {},
    "warp": {"cup_place": {"impl": "warp"},
             "conveyor_cup": {"impl": "warp", "belt_emulation": False, "belt_surfacevel": True}},
}


def backend_env(name: str, impl: str):
    """The shared env `name` on backend `impl` (BACKEND_OVERRIDES), so every test compiles it once."""
    import envs

    return envs.make(name, **BACKEND_OVERRIDES[impl].get(name, {}))


def random_walk_dataset(n: int = 240, length: int = 40, obs_dim: int = 5, action_dim: int = 3):
    """A normalised device dataset of n // length random-walk episodes (seeded): the trainer-level tests'
    data (horizon 8, 2 observation steps, 4 executed), where only the arithmetic is checked, not learning."""
    import numpy as np

    from secd_jax import data as data_lib
    from secd_jax import normalizer

    rng = np.random.default_rng(0)
    obs = np.cumsum(rng.normal(size=(n, obs_dim)).astype(np.float32) * 0.1, axis=0)
    actions = np.cumsum(rng.normal(size=(n, action_dim)).astype(np.float32) * 0.1, axis=0)
    store = data_lib.EpisodeStore(obs={"state": obs}, actions=actions,
                                  episode_ends=np.arange(1, n // length + 1) * length, obs_keys=("state",))
    ds = data_lib.to_device(store, horizon=8, n_obs_steps=2, n_action_steps=4)
    return data_lib.normalize_dataset(ds, normalizer.fit(store.state_obs()), normalizer.fit(store.actions))


@pytest.fixture
def x64():
    """Run a test body in float64 (gradient checks, golden parity)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="session")
def data_dir() -> pathlib.Path:
    """tests/data: everything the tests read lives in the repository, so a plain clone passes."""
    return DATA


# Tiny settings for end-to-end CLI runs of every method (plumbing, not learning): a 2-level U-Net of
# widths 8/16, 2 optimiser steps, 2 evaluation episodes of 16 control steps.
TINY_RUN = [
    "--policy.network.down_dims=[8,16]",
    "--policy.network.embed_dim=8",
    "--policy.network.n_groups=4",
    "--task.env.episode_length=16",
    "--train.steps=2",
    "--train.steps_per_iter=2",
    "--train.batch_size=4",
    "--eval.num_episodes=2",
    "--run.eval_every=1",
    "--run.checkpoint_every=1",
    "--run.videos=0",
    "--run.progress=false",
    "--run.tensorboard=false",
]


@pytest.fixture(scope="session")
def tiny_run_args() -> list[str]:
    return list(TINY_RUN)


@pytest.fixture(scope="session")
def tiny_cup_place_demos(tmp_path_factory) -> pathlib.Path:
    """Four expert demonstrations of Cup Place in a RoboMimic-layout file (generated once per worker)."""
    import envs
    from envs import demos

    env = envs.make("cup_place")
    episodes, _ = demos.generate(env, 4, batch=4, seed=0, progress=False)
    path = tmp_path_factory.mktemp("demos") / "cup_place_4.hdf5"
    demos.write_demos(str(path), episodes, demos.env_args(env))
    return path


@pytest.fixture(scope="module")
def unoptimized_xla():
    """XLA's expensive optimisations off for a module of plumbing tests (tiny networks, a few steps,
    numbers compared only with numbers made under the same setting): LLVM at -O0 compiles a tiny
    training step ~3x and an MJX rollout ~2x faster on 2 CPU cores (benchmarks/_quick.py measured it),
    and those tests run almost nothing but compilations. Learning tests keep the optimisations: they
    execute thousands of steps. Restored afterwards, since the setting is process-wide."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)


_GL_PROBE = (
    "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>');"
    "r = mujoco.Renderer(m, 16, 16); r.update_scene(mujoco.MjData(m)); r.render(); r.close()"
)


@pytest.fixture(scope="session")
def gl_backend():
    """First MUJOCO_GL backend that can render here (egl, then osmesa), or None: rendering tests skip
    (or leave their rendering part out) on a machine without a headless GL library."""
    import os
    import subprocess
    import sys

    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend)
        if backend == "osmesa":
            env["PYOPENGL_PLATFORM"] = "osmesa"
        if subprocess.run([sys.executable, "-c", _GL_PROBE], env=env, capture_output=True, timeout=120).returncode == 0:
            return backend
    return None
