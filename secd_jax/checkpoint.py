"""Checkpoints: EMA and raw parameters, optimiser state, step, RNG, normalisers and the full config.

Layout of a run directory:
    ckpt_00012000.npz    every leaf of the TrainState (and normalisers) under its "/"-joined tree path
    ckpt_00012000.json   metadata: step, config, metrics, the leaf list (written before the .npz)
    last.json            pointer to the newest complete checkpoint (replaced atomically)
    best.npz / best.json the checkpoint with the best evaluation so far
Every file is written to a temporary name in the same directory, flushed, fsync'ed and renamed, so a
crash (even SIGKILL) at any point leaves the previous checkpoint and pointer intact. Only the newest
`keep_last` step checkpoints are kept (plus best).
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import zipfile
from typing import Any, Mapping

import jax
import numpy as np

from secd_jax import _io, _tree

FORMAT = "secd-jax-checkpoint-v1"


def flatten(tree: Any) -> dict[str, np.ndarray]:
    """{path: host array} for every leaf (typed PRNG keys are stored as their raw data)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = jax.random.key_data(leaf) if jax.dtypes.issubdtype(getattr(leaf, "dtype", np.float32), jax.dtypes.prng_key) else leaf
        out[_tree.path_str(path)] = np.asarray(arr)
    return out


def unflatten(template: Any, arrays: Mapping[str, np.ndarray], *, where: str = "checkpoint") -> Any:
    """Rebuild `template`'s tree from `arrays`; every path must be present with the same shape/dtype."""
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(template)
    want = [_tree.path_str(p) for p, _ in leaves_with_path]
    missing = [k for k in want if k not in arrays]
    extra = sorted(set(arrays) - set(want))
    if missing or extra:
        raise ValueError(
            f"{where} does not match this model: missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {extra[:5]}{'...' if len(extra) > 5 else ''}"
        )
    leaves = []
    for (path, ref), name in zip(leaves_with_path, want):
        arr = arrays[name]
        ref_shape = np.shape(ref)
        if tuple(arr.shape) != tuple(ref_shape):
            raise ValueError(f"{where}: leaf {name!r} has shape {list(arr.shape)}, the model expects {list(ref_shape)}")
        leaves.append(jax.numpy.asarray(arr, dtype=getattr(ref, "dtype", arr.dtype)))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _atomic_write_bytes(path: pathlib.Path, write) -> None:
    _io.atomic_write_bytes(path, write)


def _atomic_json(path: pathlib.Path, obj: Any) -> None:
    _atomic_write_bytes(path, lambda fh: fh.write((json.dumps(obj, indent=1, default=_json_default) + "\n").encode()))


def _json_default(x):
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def save(
    run_dir: str | os.PathLike,
    step: int,
    tree: Any,
    *,
    config: Mapping[str, Any],
    metrics: Mapping[str, Any] | None = None,
    keep_last: int = 3,
    is_best: bool = False,
) -> pathlib.Path:
    """Write checkpoint `step` of `tree` (TrainState + normalisers, any pytree) atomically."""
    run = pathlib.Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    name = f"ckpt_{int(step):08d}"
    meta = write(run / f"{name}.npz", step, tree, config=config, metrics=metrics)
    if is_best:  # a hard link where possible: a 3-seed full-size checkpoint is ~3 GB, its copy as much again
        _io.atomic_link_or_copy(run / f"{name}.npz", run / "best.npz")
        _atomic_json(run / "best.json", dict(meta, source=name))
    # The pointer moves last: until here the previous checkpoint stays the one `latest` returns.
    _atomic_json(run / "last.json", {"checkpoint": name, "step": int(step)})
    _prune(run, keep_last)
    return run / f"{name}.npz"


def write(path: str | os.PathLike, step: int, tree: Any, *, config: Mapping[str, Any],
          metrics: Mapping[str, Any] | None = None, **extra) -> dict:
    """Write one checkpoint file pair, `path` (.npz) and its .json metadata (`extra` keys added),
    atomically, outside the ckpt_* sequence (a swept run's per-value best); returns the metadata."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = flatten(tree)
    meta = {"format": FORMAT, "step": int(step), "config": config, "metrics": dict(metrics or {}), "leaves": sorted(arrays),
            **extra}
    _atomic_json(path.with_suffix(".json"), meta)
    _atomic_write_bytes(path, lambda fh: np.savez(fh, **arrays))
    return meta


def _prune(run: pathlib.Path, keep_last: int) -> None:
    ckpts = sorted(run.glob("ckpt_*.npz"))
    for old in ckpts[: max(0, len(ckpts) - keep_last)]:
        old.unlink(missing_ok=True)
        old.with_suffix(".json").unlink(missing_ok=True)
    for tmp in run.glob(".*.tmp-*"):
        tmp.unlink(missing_ok=True)  # leftovers of a killed writer


def _read_json(path: pathlib.Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON (truncated or empty? {exc})") from None


def _check_readable(path: pathlib.Path) -> None:
    """Cheap completeness check (no arrays read): metadata JSON parses, the .npz's zip directory
    (written last, at the file's end) is intact and lists every leaf the metadata names."""
    meta_path = path.with_suffix(".json")
    if not path.exists() or not meta_path.exists():
        raise ValueError(f"no checkpoint at {path} (needs {path.name} and {meta_path.name})")
    meta = _read_json(meta_path)
    try:
        with zipfile.ZipFile(path) as z:
            names = {n[:-4] if n.endswith(".npy") else n for n in z.namelist()}
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"checkpoint {path} is unreadable ({exc})") from None
    missing = set(meta.get("leaves", [])) - names if isinstance(meta, dict) else {"<metadata>"}
    if missing:
        raise ValueError(f"checkpoint {path} lacks {len(missing)} array(s), e.g. {sorted(missing)[:3]}")


def latest(run_dir: str | os.PathLike) -> pathlib.Path | None:
    """The newest readable checkpoint of a run directory, or None when it holds none.

    `last.json` names the newest one. If that checkpoint (or the pointer itself) is missing or
    unreadable, e.g. a disk filled up or a file was cut short by hand, the newest earlier checkpoint
    that loads is used instead, with a warning on stderr: resuming loses the steps after it, nothing else.
    """
    run = pathlib.Path(run_dir)
    pointer = run / "last.json"
    candidates = sorted(run.glob("ckpt_*.npz"), reverse=True)
    if not pointer.exists() and not candidates:
        return None
    problem = None
    try:
        name = _read_json(pointer)["checkpoint"] if pointer.exists() else None
    except (ValueError, KeyError, TypeError) as exc:
        name, problem = None, f"{pointer} is unreadable ({exc})"
    if name is not None:
        path = run / f"{name}.npz"
        try:
            _check_readable(path)
            return path
        except ValueError as exc:
            problem = str(exc)
    elif problem is None:
        problem = f"{pointer} is missing"
    for path in candidates:
        try:
            _check_readable(path)
        except ValueError:
            continue
        print(f"warning: {problem}; using {path.name}, the newest readable checkpoint", file=sys.stderr)
        return path
    raise ValueError(f"{run} holds no readable checkpoint ({problem}); start a new run.out_dir")


def load(path: str | os.PathLike, template: Any | None = None) -> tuple[Any, dict]:
    """(tree, metadata) from a checkpoint .npz; with `template` the tree is rebuilt into its structure."""
    path = pathlib.Path(path)
    meta_path = path.with_suffix(".json")
    if not path.exists() or not meta_path.exists():
        raise ValueError(f"no checkpoint at {path} (needs {path.name} and {meta_path.name})")
    meta = _read_json(meta_path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{meta_path} is not a {FORMAT} file (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # truncated / corrupt zip
        raise ValueError(f"checkpoint {path} is unreadable ({exc}); use an earlier one") from exc
    if template is None:
        return arrays, meta
    return unflatten(template, arrays, where=str(path)), meta


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any], *, ignore: tuple[str, ...] = ()) -> list[str]:
    """Dotted keys whose values differ between two nested config dicts (prefixes in `ignore` skipped)."""

    def walk(a, b, prefix):
        diffs = []
        keys = set(a) | set(b) if isinstance(a, Mapping) and isinstance(b, Mapping) else None
        if keys is None:
            return [] if a == b else [prefix]
        for k in sorted(keys):
            key = f"{prefix}.{k}" if prefix else str(k)
            if any(key == i or key.startswith(i + ".") for i in ignore):
                continue
            if k not in a or k not in b:
                diffs.append(key)
            else:
                diffs.extend(walk(a[k], b[k], key))
        return diffs

    return walk(json.loads(json.dumps(saved, default=_json_default)), json.loads(json.dumps(current, default=_json_default)), "")
