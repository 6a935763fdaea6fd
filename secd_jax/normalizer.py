"""Per-dimension affine normalisers for observations and actions (Diffusion Policy's LinearNormalizer modes).

Every mode is affine, y = x * scale + offset, so `normalize` / `unnormalize` are one code path and only
`fit` knows the mode:

- "limits" (the paper's, DP's default): per-dimension min-max to [-1, 1]; scale = 2 / (max - min),
  offset = -1 - scale * min. A dimension with range < range_eps gets scale 1 and offset -min, so the
  constant maps to 0 instead of blowing up.
  `min_range` (0 = DP's rule above) floors the range: a dimension whose range r is below it is mapped
  with scale 2 / min_range about its midpoint, so it fills only [-r / min_range, r / min_range]. This is
  what a nearly constant dimension needs: with DP's rule a range just above range_eps (a rotation
  entry that jitters by 1e-3 under contact) gets a gain of ~2000, and a closed-loop deviation of a few
  milliradians lands the policy's input at +-30, far outside anything it was trained on; and an action
  dimension that never varies comes back from the network with its error multiplied by 1 instead of
  min_range / 2 (see `fit`).
- "gaussian": scale = 1 / std, offset = -mean / std. As in DP, a dimension with std < range_eps gets
  scale 1 and offset -mean (the std is floored by replacing it with 1, mapping the constant to 0).
- "identity": scale 1, offset 0 (DP's treatment of RoboMimic delta actions).
- "global_absmax": DP's RoboMimic low-dim obs normaliser: ONE scale 1 / max|x| over every element,
  shared by all dims, offset 0 (scale 1 if max|x| < range_eps).

`fit` returns a `NormParams`: a dict {"scale", "offset", "min", "max", "mean", "std": [D] arrays,
"mode": str}. It is registered as a pytree whose leaves are the arrays only (the mode is static
metadata), so it can be passed straight into jitted functions, and it is still read like a dict.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax._validate import check_finite, check_float

MODES = ("limits", "gaussian", "identity", "global_absmax")
_ARRAY_KEYS = ("scale", "offset", "min", "max", "mean", "std")
_META_KEYS = ("mode", "dtype")


class NormParams(dict):
    """A fitted normaliser: {"scale": [D], "offset": [D], "min"/"max"/"mean"/"std": [D] fit-data stats,
    "mode": str}. As a pytree its children are the arrays (keyed like a dict); "mode" is static."""


def _flatten_with_keys(p: NormParams):
    keys = tuple(sorted(k for k in p if k != "mode"))
    return [(jax.tree_util.DictKey(k), p[k]) for k in keys], (keys, p.get("mode"))


def _unflatten(aux, children) -> NormParams:
    keys, mode = aux
    out = NormParams(zip(keys, children))
    if mode is not None:
        out["mode"] = mode
    return out


jax.tree_util.register_pytree_with_keys(NormParams, _flatten_with_keys, _unflatten)


def fit(x: Any, mode: str = "limits", *, range_eps: float = 1e-4, min_range: float = 0.0,
        dtype: Any = np.float32) -> NormParams:
    """Fit a normaliser to data x [N, D] (or [..., D]: leading dims are pooled). Runs on the host (NumPy).

    Statistics are computed in float64 and stored as `dtype` arrays [D]. min_range ("limits" only; in
    the data's units): ranges below it are floored to it, centred on the dimension's midpoint, so no
    dimension's gain exceeds 2 / min_range (0 = DP's behaviour).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
    range_eps = check_float("range_eps", range_eps, low=0.0)
    min_range = check_float("min_range", min_range, low=0.0)
    if min_range and mode != "limits":
        raise ValueError(f"min_range applies to mode 'limits' only; got mode {mode!r}")
    arr = np.asarray(x)
    if arr.ndim < 2:
        raise ValueError(f"x must have shape [N, D] (samples, dims); got shape {list(arr.shape)}")
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"x must be a real numeric array; got dtype {arr.dtype}")
    arr = arr.reshape(-1, arr.shape[-1]).astype(np.float64)
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"x must hold at least one sample of at least one dim; got shape {list(arr.shape)}")
    check_finite("x", arr)

    lo, hi = arr.min(axis=0), arr.max(axis=0)
    mean, std = arr.mean(axis=0), arr.std(axis=0)
    d = arr.shape[1]
    if mode == "limits":
        span = np.maximum(hi - lo, min_range)
        const = span < range_eps
        scale = np.where(const, 1.0, 2.0 / np.where(const, 1.0, span))
        # -scale * midpoint (= -1 - scale * lo when the range is not floored)
        offset = np.where(const, -lo, -scale * 0.5 * (lo + hi))
    elif mode == "gaussian":
        const = std < range_eps
        scale = np.where(const, 1.0, 1.0 / np.where(const, 1.0, std))
        offset = -mean * scale
    elif mode == "identity":
        scale, offset = np.ones(d), np.zeros(d)
    else:  # global_absmax
        max_abs = float(np.abs(arr).max())
        scale = np.full(d, 1.0 if max_abs < range_eps else 1.0 / max_abs)
        offset = np.zeros(d)
    stats = {"scale": scale, "offset": offset, "min": lo, "max": hi, "mean": mean, "std": std}
    out = NormParams({k: np.asarray(v, dtype=dtype) for k, v in stats.items()})
    out["mode"] = mode
    return out


def _check_params(params: Any) -> None:
    if not isinstance(params, Mapping) or "scale" not in params or "offset" not in params:
        raise ValueError("params must be a normaliser from normalizer.fit (a dict with 'scale' and 'offset')")


def _prepare(params: Any, x: Any) -> tuple[jax.Array, jax.Array, jax.Array]:
    _check_params(params)
    scale, offset = jnp.asarray(params["scale"]), jnp.asarray(params["offset"])
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(scale.dtype)
    d = scale.shape[-1]
    if x.ndim < 1 or x.shape[-1] != d:
        raise ValueError(f"x must have shape [..., {d}] (last dim = the normaliser's D); got {list(x.shape)}")
    return x, scale.astype(x.dtype), offset.astype(x.dtype)


def normalize(params: Mapping[str, Any], x: Any) -> jax.Array:
    """x [..., D] -> x * scale + offset [..., D] (jittable; keeps x's float dtype)."""
    x, scale, offset = _prepare(params, x)
    return x * scale + offset


def unnormalize(params: Mapping[str, Any], y: Any) -> jax.Array:
    """y [..., D] -> (y - offset) / scale [..., D], the inverse of `normalize`."""
    y, scale, offset = _prepare(params, y)
    return (y - offset) / scale


# ------------------------------------------------------------------------------------ save/load


def _is_single(obj: Any) -> bool:
    return isinstance(obj, Mapping) and "scale" in obj


def _named(obj: Any) -> tuple[bool, dict[str, Mapping[str, Any]]]:
    if _is_single(obj):
        _check_params(obj)
        return True, {"": obj}
    if not isinstance(obj, Mapping) or not obj:
        raise ValueError("params must be a normaliser or a non-empty dict of named normalisers")
    for name, p in obj.items():
        if not isinstance(name, str) or not name or "/" in name or name in _ARRAY_KEYS + _META_KEYS:
            raise ValueError(f"normaliser names must be non-empty strings without '/', not {_ARRAY_KEYS + _META_KEYS}; got {name!r}")
        if not _is_single(p):
            raise ValueError(f"params[{name!r}] must be a normaliser from normalizer.fit")
    return False, dict(obj)


def save(path: str | pathlib.Path, params: Mapping[str, Any]) -> None:
    """Write one normaliser or a dict of named ones ({"obs": ..., "action": ...}) to .npz or .json."""
    path = pathlib.Path(path)
    single, named = _named(params)
    if path.suffix == ".npz":
        flat = {}
        for name, p in named.items():
            pre = "" if single else f"{name}/"
            for k, v in p.items():
                flat[pre + k] = np.asarray(v) if k != "mode" else np.array(str(v))
        with open(path, "wb") as f:
            np.savez(f, **flat)
    elif path.suffix == ".json":
        doc = {}
        for name, p in named.items():
            entry = {k: str(v) if k == "mode" else np.asarray(v).tolist() for k, v in p.items()}
            entry["dtype"] = str(np.asarray(p["scale"]).dtype)
            doc[name] = entry
        path.write_text(json.dumps(doc[""] if single else doc, indent=1))
    else:
        raise ValueError(f"path must end in .npz or .json; got {str(path)!r}")


def _build(entry: Mapping[str, Any], dtype: Any, where: str) -> NormParams:
    missing = [k for k in ("scale", "offset") if k not in entry]
    if missing:
        raise ValueError(f"{where} is missing {missing}")
    out = NormParams({k: np.asarray(v, dtype=dtype) for k, v in entry.items() if k not in _META_KEYS})
    if "mode" in entry:
        out["mode"] = str(entry["mode"])
    return out


def load(path: str | pathlib.Path) -> NormParams | dict[str, NormParams]:
    """Read what `save` wrote: a NormParams, or a dict of named NormParams."""
    path = pathlib.Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
        groups: dict[str, dict[str, Any]] = {}
        for key, v in flat.items():
            name, _, leaf = key.rpartition("/")
            groups.setdefault(name, {})[leaf] = v.item() if leaf == "mode" else v
        built = {n: _build(g, g["scale"].dtype if "scale" in g else None, f"{path}[{n!r}]") for n, g in groups.items()}
    elif path.suffix == ".json":
        doc = json.loads(path.read_text())
        groups = {"": doc} if _is_single(doc) else doc
        built = {n: _build(g, np.dtype(g.get("dtype", "float32")), f"{path}[{n!r}]") for n, g in groups.items()}
    else:
        raise ValueError(f"path must end in .npz or .json; got {str(path)!r}")
    return built[""] if set(built) == {""} else built
