"""Input validation shared by every public entry point.

Validation happens on concrete (host) values before anything is traced, so a bad argument fails with a
message naming the argument and the allowed range instead of a shape error deep inside XLA. Inside a
trace (`jax.core.Tracer` values) value checks are skipped: shapes are still checked because they are
static.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import numpy as np


def is_traced(x: Any) -> bool:
    """True when `x` is an abstract value inside jit/vmap/grad (its values are unknown)."""
    return isinstance(x, jax.core.Tracer)


def check_hparam(name: str, value: Any, **bounds) -> Any:
    """`check_float` for a hyperparameter a sweep may trace (`secd_jax.sweep`): a traced value passes
    unchanged (each swept value was validated on the host, through its config), a concrete one is
    checked against `bounds` and returned as a float."""
    if is_traced(value):
        return value
    return check_float(name, value, **bounds)


def check_finite(name: str, x: Any) -> None:
    """Raise ValueError if a concrete array holds NaN or inf."""
    if x is None or is_traced(x):
        return
    arr = np.asarray(x)
    if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name} must be finite; it holds {bad} NaN/inf value(s) out of {arr.size}")


def check_ndim(name: str, x: Any, min_ndim: int, layout: str) -> None:
    if np.ndim(x) < min_ndim:
        raise ValueError(f"{name} must have at least {min_ndim} dims {layout}; got shape {tuple(np.shape(x))}")


def check_shape(name: str, x: Any, shape: Sequence[int | None], layout: str) -> None:
    """Check an exact rank and the given dims (None = any)."""
    got = tuple(np.shape(x))
    if len(got) != len(shape) or any(s is not None and g != s for g, s in zip(got, shape)):
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {want} {layout}; got {list(got)}")


def check_int(name: str, value: Any, *, min_value: int | None = None, max_value: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer; got {value!r}")
    value = int(value)
    if min_value is not None and value < min_value:
        raise ValueError(f"{name} must be >= {min_value}; got {value}")
    if max_value is not None and value > max_value:
        raise ValueError(f"{name} must be <= {max_value}; got {value}")
    return value


def check_float(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
) -> float:
    """Validate a concrete Python/NumPy scalar against an interval and return it as float."""
    if is_traced(value):
        raise ValueError(f"{name} must be a static Python number, not a traced value")
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number; got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite; got {value}")
    lo_ok = low is None or (value >= low if low_inclusive else value > low)
    hi_ok = high is None or (value <= high if high_inclusive else value < high)
    if not (lo_ok and hi_ok):
        lb = "-inf" if low is None else f"{low:g}"
        hb = "inf" if high is None else f"{high:g}"
        interval = f"{'[' if low_inclusive else '('}{lb}, {hb}{']' if high_inclusive else ')'}"
        raise ValueError(f"{name} must lie in {interval}; got {value:g}")
    return value
