"""Shared test set-up: a persistent XLA compilation cache (JAX/MJX compile slowly on 2 CPU cores)."""

from __future__ import annotations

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

SHARED = pathlib.Path(__file__).resolve().parent.parent.parent / "shared"


@pytest.fixture
def x64():
    """Run a test body in float64 (gradient checks, golden parity)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="session")
def shared_dir() -> pathlib.Path:
    if not SHARED.exists():
        pytest.fail(f"the shared specifications folder is missing: {SHARED}")
    return SHARED
