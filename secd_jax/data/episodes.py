"""Episode storage and the importers that fill it (RoboMimic HDF5, Diffusion Policy zarr).

An `EpisodeStore` is the host-side (NumPy) form of a demonstration dataset, laid out like Diffusion
Policy's replay buffer: every per-step array is the concatenation of all episodes along axis 0, and
`episode_ends` [E] holds the cumulative end index of each episode (DP's `meta/episode_ends`), so
episode e covers frames `episode_ends[e-1] : episode_ends[e]` (with `episode_ends[-1] = 0`).

Observation keys come in two kinds, told apart by rank:
- low-dim keys ([N, D]; a per-step scalar [N] is stored as [N, 1]) are concatenated in `obs_keys`
  order into the state-observation vector (`EpisodeStore.state_obs()`), as DP's RoboMimic low-dim
  loader does;
- array keys ([N, ...] of rank >= 3, i.e. images [N, H, W, C]) are kept apart for an image encoder.

`read_robomimic_hdf5` is the one reader of the RoboMimic HDF5 layout (`envs.demos` writes it): it
returns the demos one by one with their `states`/`rewards`/`dones` (replay, rendering, diagnosis), and
`from_robomimic_hdf5` concatenates its output into an EpisodeStore (training). A truncated, unfinished
or internally inconsistent file raises `IncompleteDemoFileError` (a ValueError).

Everything here runs once on the host; `secd_jax.data.sampler` moves a store to the device.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re
from typing import Any, Mapping, Sequence

import numpy as np

# Attributes a writer may set to False while a file is being written (envs/demos.py sets `complete`
# on the `data` group, False until its last write); a file that still says False was never finished
# and must not be trained on. Files from RoboMimic itself carry none and are accepted after the
# structural checks.
_COMPLETION_ATTRS = ("secd_complete", "complete", "completed")

_DEMO_RE = re.compile(r"^demo_(\d+)$")

# Per-step datasets of a demo group besides obs/<key> and the actions (RoboMimic's layout).
DEMO_EXTRAS = ("states", "rewards", "dones")

# What the simulator was stepped with, where it differs from the recorded labels `actions`: written by
# `secd demos --perturb` (DART data, envs.demos.perturbed_expert). Training reads `actions`; replaying a
# demo needs these.
EXECUTED_ACTIONS = "executed_actions"


def stepped_actions(demo: Mapping[str, Any]) -> np.ndarray:
    """The actions a demo read with `extras` including EXECUTED_ACTIONS stepped its simulator with [T, Da]:
    its executed_actions where recorded, else its actions (the two are the same in an unperturbed file)."""
    executed = demo.get(EXECUTED_ACTIONS)
    return np.asarray(demo["actions"] if executed is None else executed)


class IncompleteDemoFileError(ValueError):
    """The demo file is truncated, was interrupted while being written, or is internally inconsistent."""


def _readonly(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x)
    x.setflags(write=False)
    return x


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeStore:
    """Concatenated per-step arrays of E episodes, N frames in all.

    Fields:
      obs: obs key -> [N, ...] array (low-dim keys [N, D], image keys [N, H, W, C]).
      actions: [N, Da].
      episode_ends: [E] int64, strictly increasing, episode_ends[-1] == N (DP's meta/episode_ends).
      obs_keys: the order of the observation keys (the state vector concatenates the low-dim ones
        in this order); defaults to the insertion order of `obs`.
      episode_names: [E] names used in error messages (e.g. "demo_7"); defaults to "episode <i>".
      metadata: free-form facts about the source (format, path, env_args, ...).

    Arrays are made read-only so the frozen dataclass is immutable in practice. Validation names the
    offending key and episode: lengths must agree, float data must be finite.
    """

    obs: Mapping[str, np.ndarray]
    actions: np.ndarray
    episode_ends: np.ndarray
    obs_keys: tuple[str, ...] = ()
    episode_names: tuple[str, ...] = ()
    metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        obs_keys = tuple(self.obs_keys) if self.obs_keys else tuple(self.obs)
        if set(obs_keys) != set(self.obs) or len(set(obs_keys)) != len(obs_keys):
            raise ValueError(f"obs_keys must list each key of obs exactly once; got obs_keys={list(obs_keys)}, "
                             f"obs has {list(self.obs)}")
        actions = np.asarray(self.actions)
        if actions.ndim == 1:
            actions = actions[:, None]
        if actions.ndim != 2:
            raise ValueError(f"actions must have shape [N, Da]; got {list(actions.shape)}")
        n = actions.shape[0]
        ends = np.asarray(self.episode_ends)
        if ends.ndim != 1 or ends.size == 0:
            raise ValueError(f"episode_ends must be a non-empty 1-D array [E]; got shape {list(ends.shape)} "
                             "(the dataset holds no episodes)")
        if ends.dtype.kind not in "iu":
            if not np.all(ends == np.round(ends)):
                raise ValueError(f"episode_ends must hold integers; got dtype {ends.dtype}")
        ends = ends.astype(np.int64)
        if ends[0] <= 0 or np.any(np.diff(ends) <= 0):
            raise ValueError("episode_ends must be strictly increasing and positive (every episode needs at "
                             f"least one frame); got {ends[:8].tolist()}{' ...' if ends.size > 8 else ''}")
        if ends[-1] != n:
            raise ValueError(f"episode_ends[-1] must equal the number of frames N = len(actions) = {n}; "
                             f"got {int(ends[-1])}")
        names = tuple(self.episode_names) if self.episode_names else tuple(f"episode {i}" for i in range(ends.size))
        if len(names) != ends.size:
            raise ValueError(f"episode_names must have one name per episode ({ends.size}); got {len(names)}")
        obs = {}
        for k in obs_keys:
            v = np.asarray(self.obs[k])
            if v.ndim == 1:
                v = v[:, None]
            if v.ndim == 0 or v.shape[0] != n:
                raise ValueError(f"obs[{k!r}] must have N = {n} frames along axis 0 (as many as actions); "
                                 f"got shape {list(v.shape)}")
            obs[k] = _readonly(v)
        object.__setattr__(self, "obs", obs)
        object.__setattr__(self, "obs_keys", obs_keys)
        object.__setattr__(self, "actions", _readonly(actions))
        object.__setattr__(self, "episode_ends", _readonly(ends))
        object.__setattr__(self, "episode_names", names)
        object.__setattr__(self, "metadata", dict(self.metadata))
        for k in obs_keys:
            self._check_finite(f"obs[{k!r}]", obs[k])
        self._check_finite("actions", actions)

    def _check_finite(self, name: str, x: np.ndarray) -> None:
        if x.dtype.kind not in "fc":
            return
        finite = np.isfinite(x).reshape(x.shape[0], -1).all(axis=1)
        if finite.all():
            return
        frame = int(np.argmin(finite))
        ep = int(np.searchsorted(self.episode_ends, frame, side="right"))
        start = 0 if ep == 0 else int(self.episode_ends[ep - 1])
        raise ValueError(f"{name} holds NaN/inf in {self.episode_names[ep]} (episode index {ep}) at step "
                         f"{frame - start} (frame {frame}); {int((~finite).sum())} bad frame(s) in all")

    # ---- sizes -------------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def episode_starts(self) -> np.ndarray:
        """[E] first frame of each episode."""
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        """[E] frames per episode."""
        return np.diff(np.concatenate([[0], self.episode_ends])).astype(np.int64)

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    # ---- observation kinds -------------------------------------------------------------------------
    @property
    def low_dim_keys(self) -> tuple[str, ...]:
        """Keys of rank 2 ([N, D]), in obs_keys order: the parts of the state vector."""
        return tuple(k for k in self.obs_keys if self.obs[k].ndim == 2)

    @property
    def image_keys(self) -> tuple[str, ...]:
        """Keys of rank >= 3 ([N, H, W, C] and alike): kept apart from the state vector."""
        return tuple(k for k in self.obs_keys if self.obs[k].ndim >= 3)

    @property
    def obs_dims(self) -> tuple[int, ...]:
        """Width of each low-dim key in the state vector, in low_dim_keys order."""
        return tuple(int(self.obs[k].shape[1]) for k in self.low_dim_keys)

    def state_obs(self, dtype: Any = np.float32) -> np.ndarray:
        """[N, Do] the low-dim keys concatenated in obs_keys order (Do = 0 if there are none)."""
        keys = self.low_dim_keys
        if not keys:
            return np.zeros((self.num_frames, 0), dtype)
        return np.concatenate([self.obs[k].astype(dtype, copy=False) for k in keys], axis=1)

    # ---- episode access ----------------------------------------------------------------------------
    def episode(self, index: int) -> dict[str, Any]:
        """One episode as {"obs": {key: [T, ...]}, "actions": [T, Da]} (views, no copy)."""
        if not -self.num_episodes <= index < self.num_episodes:
            raise ValueError(f"episode index must lie in [0, {self.num_episodes}); got {index}")
        index %= self.num_episodes
        lo, hi = int(self.episode_starts[index]), int(self.episode_ends[index])
        return {"obs": {k: v[lo:hi] for k, v in self.obs.items()}, "actions": self.actions[lo:hi]}

    def select_episodes(self, indices: Sequence[int] | np.ndarray) -> "EpisodeStore":
        """A new store holding only the given episodes, in the given order ([E'] int indices)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            raise ValueError("select_episodes needs at least one episode index")
        if idx.min() < 0 or idx.max() >= self.num_episodes:
            raise ValueError(f"episode indices must lie in [0, {self.num_episodes}); got min {idx.min()}, max {idx.max()}")
        starts, ends = self.episode_starts[idx], self.episode_ends[idx]
        frames = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)])
        meta = dict(self.metadata)
        meta["selected_episodes"] = idx.tolist()
        return EpisodeStore(
            obs={k: self.obs[k][frames] for k in self.obs_keys},
            actions=self.actions[frames],
            episode_ends=np.cumsum(ends - starts),
            obs_keys=self.obs_keys,
            episode_names=tuple(self.episode_names[i] for i in idx),
            metadata=meta,
        )

    def __repr__(self) -> str:
        shapes = ", ".join(f"{k}: {list(self.obs[k].shape)} {self.obs[k].dtype}" for k in self.obs_keys)
        return (f"EpisodeStore(episodes={self.num_episodes}, frames={self.num_frames}, obs={{{shapes}}}, "
                f"actions={list(self.actions.shape)} {self.actions.dtype}, source={self.metadata.get('path')})")


def _check_complete(attrs: Mapping[str, Any], where: str, path: Any) -> None:
    for name in _COMPLETION_ATTRS:
        if name in attrs:
            value = attrs[name]
            if isinstance(value, bytes):
                value = value.decode()
            if isinstance(value, str):
                value = value.strip().lower() in ("1", "true", "yes")
            if not bool(np.asarray(value).item()):
                raise IncompleteDemoFileError(f"{path} is incomplete: attribute {where}{name} is False, so its writer "
                                              "did not finish (interrupted run?); regenerate the file before training "
                                              "on it")


def _attr_to_python(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def read_robomimic_hdf5(
    path: str | pathlib.Path,
    obs_keys: Sequence[str] | None = None,
    *,
    action_key: str = "actions",
    max_episodes: int | None = None,
    extras: Sequence[str] = DEMO_EXTRAS,
    optional: Sequence[str] = ("states",),
) -> dict[str, Any]:
    """Read a RoboMimic-layout HDF5 file demo by demo.

    Layout: `data/demo_<i>/obs/<key>` [T, ...], `data/demo_<i>/<action_key>` [T, Da], the per-step
    `extras` (`states` [T, S], `rewards` [T], `dones` [T]), attribute `num_samples` = T per demo, and
    `data` attributes `total` (sum of T), `env_args` (JSON) and, from `envs.demos.write_demos`,
    `complete` (set True by the writer's last write). Demos are taken in the order of their integer
    index (demo_9 before demo_10), the first `max_episodes` of them if given.

    obs_keys: the observation keys to read (None: every key of each demo's obs group).
    extras: per-step datasets read besides obs and actions; one missing from a demo raises
      IncompleteDemoFileError unless it is listed in `optional` (then its entry is None).

    Returns {"env_args": dict (the parsed `env_args` attribute, {} without one), "metadata": dict
    (format, path, action_key, num_demos_in_file, every `data` attribute, filter_keys), "names":
    ["demo_<i>", ...], "demos": [{"obs": {key: [T, ...]}, "actions": [T, Da], <extra>: [T, ...] | None}]}
    ("actions" holds the `action_key` dataset).

    Raises FileNotFoundError for a missing file; IncompleteDemoFileError (a ValueError) for a file
    that is not readable HDF5 (truncated), marked unfinished (`secd_complete`/`complete` attribute
    False), damaged, or inconsistent (num_samples / total / per-step lengths disagree); ValueError for
    an empty file and for missing obs or action keys (listing the available ones).
    """
    import h5py

    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"RoboMimic HDF5 file not found: {path}")
    if obs_keys is not None:
        obs_keys = _check_keys_arg(obs_keys)
    if max_episodes is not None and (isinstance(max_episodes, bool) or not isinstance(max_episodes, (int, np.integer))
                                     or max_episodes < 1):
        raise ValueError(f"max_episodes must be None or an integer >= 1; got {max_episodes!r}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:  # empty, truncated or not HDF5 at all: h5py's message names no file
        raise IncompleteDemoFileError(f"{path}: not a readable HDF5 file (empty, truncated or another format?): "
                                      f"{err}") from None
    with f:
        _check_complete(f.attrs, "/", path)
        if "data" not in f:
            raise IncompleteDemoFileError(f"{path} has no 'data' group (not a RoboMimic-layout file); top-level "
                                          f"keys: {sorted(f.keys())}")
        data = f["data"]
        _check_complete(data.attrs, "data/", path)
        demos = sorted(((int(m.group(1)), k) for k in data.keys() if (m := _DEMO_RE.match(k))))
        if not demos:
            raise ValueError(f"{path} holds no demos (no data/demo_<i> groups; data has {sorted(data.keys())})")
        reading_all = max_episodes is None or max_episodes >= len(demos)
        if max_episodes is not None:
            demos = demos[:max_episodes]
        episodes, names = [], []
        for _, name in demos:
            try:
                episodes.append(_read_demo(data[name], name, path, obs_keys, action_key, extras, optional))
            except (OSError, KeyError) as err:  # h5py: a dataset cut off by truncation, a dangling link
                raise IncompleteDemoFileError(f"{path}: damaged demo group data/{name} (truncated file?): "
                                              f"{err}") from None
            names.append(name)
        total = sum(len(ep["actions"]) for ep in episodes)
        if reading_all and "total" in data.attrs and int(data.attrs["total"]) != total:
            raise IncompleteDemoFileError(f"{path}: data attribute total = {int(data.attrs['total'])} but the demos "
                                          f"hold {total} steps (truncated or inconsistent file)")
        meta: dict[str, Any] = {"format": "robomimic_hdf5", "path": str(path), "action_key": action_key,
                                "num_demos_in_file": len(list(k for k in data.keys() if _DEMO_RE.match(k)))}
        for attr in data.attrs:
            value = _attr_to_python(data.attrs[attr])
            if attr == "env_args" and isinstance(value, str):
                try:
                    value = json.loads(value)
                except json.JSONDecodeError:
                    pass
            meta[attr] = value
        if "mask" in f:
            meta["filter_keys"] = sorted(f["mask"].keys())
    env_args = meta.get("env_args")
    return {"env_args": env_args if isinstance(env_args, dict) else {}, "metadata": meta, "names": names,
            "demos": episodes}


def _read_demo(demo, name: str, path, obs_keys, action_key: str, extras, optional) -> dict[str, Any]:
    """One demo group -> {"obs", "actions", *extras}, every per-step array checked to have T rows."""
    if action_key not in demo:
        raise ValueError(f"{path}: data/{name} has no action dataset {action_key!r}; available: "
                         f"{sorted(k for k in demo.keys() if k != 'obs')}")
    actions = np.asarray(demo[action_key][()])
    t = actions.shape[0] if actions.ndim else 0
    if "num_samples" in demo.attrs and int(demo.attrs["num_samples"]) != t:
        raise IncompleteDemoFileError(f"{path}: data/{name} attribute num_samples = {int(demo.attrs['num_samples'])} "
                                      f"but {action_key} has {t} steps (truncated or inconsistent file)")
    if t == 0:
        raise ValueError(f"{path}: data/{name}/{action_key} is empty (a demo needs at least one step)")
    if "obs" not in demo:
        raise ValueError(f"{path}: data/{name} has no 'obs' group; it holds {sorted(demo.keys())}")
    obs_group = demo["obs"]
    obs = {}
    for k in (list(obs_group.keys()) if obs_keys is None else obs_keys):
        if k not in obs_group:
            raise ValueError(f"{path}: data/{name}/obs has no key {k!r}; available obs keys: "
                             f"{sorted(obs_group.keys())}")
        v = np.asarray(obs_group[k][()])
        if v.ndim == 0 or v.shape[0] != t:
            raise IncompleteDemoFileError(f"{path}: data/{name}/obs/{k} has shape {list(v.shape)} but {action_key} "
                                          f"has {t} steps; obs and actions must have the same length")
        obs[k] = v
    ep: dict[str, Any] = {"obs": obs, "actions": actions}
    for k in extras:
        if k not in demo:
            if k in optional:
                ep[k] = None
                continue
            raise IncompleteDemoFileError(f"{path}: data/{name} has no {k!r} dataset; it holds {sorted(demo.keys())}")
        v = np.asarray(demo[k][()])
        if v.ndim == 0 or v.shape[0] != t:
            raise IncompleteDemoFileError(f"{path}: data/{name}/{k} has shape {list(v.shape)} but {action_key} has "
                                          f"{t} steps (truncated or inconsistent file)")
        ep[k] = v
    return ep


def from_robomimic_hdf5(
    path: str | pathlib.Path,
    obs_keys: Sequence[str],
    action_key: str = "actions",
    max_episodes: int | None = None,
) -> EpisodeStore:
    """Read a RoboMimic-layout HDF5 file (`read_robomimic_hdf5`) into an EpisodeStore.

    Only `obs_keys` and the `action_key` dataset are read (`states`, `rewards`, `dones` are not needed
    for training); the state vector concatenates the low-dim obs keys in `obs_keys` order. The
    store's metadata is the reader's (format, path, env_args, total, filter_keys, ...).

    Raises what `read_robomimic_hdf5` raises (IncompleteDemoFileError for a file marked incomplete,
    truncated or inconsistent; ValueError for an empty file and missing keys), and ValueError for
    per-step shapes that differ across demos and NaN/inf data.
    """
    obs_keys = _check_keys_arg(obs_keys)
    f = read_robomimic_hdf5(path, obs_keys, action_key=action_key, max_episodes=max_episodes, extras=())
    path, eps = f["metadata"]["path"], f["demos"]
    for k in obs_keys:
        shapes = {ep["obs"][k].shape[1:] for ep in eps}
        if len(shapes) > 1:
            raise ValueError(f"{path}: obs key {k!r} has different per-step shapes across demos: {sorted(shapes)}")
    if len({ep["actions"].shape[1:] for ep in eps}) > 1:
        raise ValueError(f"{path}: {action_key} has different per-step shapes across demos")
    return EpisodeStore(
        obs={k: np.concatenate([ep["obs"][k] for ep in eps], axis=0) for k in obs_keys},
        actions=np.concatenate([ep["actions"] for ep in eps], axis=0),
        episode_ends=np.cumsum([len(ep["actions"]) for ep in eps]),
        obs_keys=obs_keys,
        episode_names=tuple(f["names"]),
        metadata=f["metadata"],
    )


def _check_keys_arg(obs_keys: Sequence[str]) -> tuple[str, ...]:
    if isinstance(obs_keys, str):
        obs_keys = (obs_keys,)
    keys = tuple(obs_keys)
    if not keys or not all(isinstance(k, str) and k for k in keys):
        raise ValueError(f"obs_keys must be a non-empty sequence of key names; got {obs_keys!r}")
    if len(set(keys)) != len(keys):
        raise ValueError(f"obs_keys must not repeat a key; got {list(keys)}")
    return keys


def _import_zarr():
    try:
        import zarr
    except ImportError:
        raise ImportError("reading Diffusion Policy zarr replay buffers needs the zarr package: "
                          "pip install secd-jax[zarr]") from None
    return zarr


def from_zarr(
    path: str | pathlib.Path,
    obs_keys: Sequence[str],
    action_key: str = "action",
) -> EpisodeStore:
    """Read a Diffusion Policy replay buffer (`data/<key>` [N, ...], `meta/episode_ends` [E]).

    Accepts zarr v2 directory stores (`*.zarr`, as DP writes them) and zip stores (`*.zarr.zip`).
    Blosc and other numcodecs compressors are decoded by zarr itself. DP's image datasets compressed
    with its registered JPEG-2000 codec additionally need `imagecodecs` and that codec registered.
    """
    zarr = _import_zarr()
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"zarr replay buffer not found: {path}")
    obs_keys = _check_keys_arg(obs_keys)
    store = None
    if path.is_file():
        if path.suffix != ".zip":
            raise ValueError(f"{path} is a file but not a .zarr.zip archive; a zarr directory store or a zip store is expected")
        zip_store_cls = getattr(getattr(zarr, "storage", None), "ZipStore", None) or getattr(zarr, "ZipStore")
    try:
        if path.is_file():
            store = zip_store_cls(str(path), mode="r")
            root = zarr.open_group(store, mode="r")
        else:
            root = zarr.open_group(str(path), mode="r")
    except Exception as err:  # zarr's GroupNotFoundError / BadZipFile name neither the problem nor always the path
        if store is not None:
            store.close()
        raise ValueError(f"{path}: not a readable zarr replay buffer (empty folder or corrupt store?): "
                         f"{type(err).__name__}: {err}") from None
    try:
        groups = set(root.group_keys())
        for g in ("data", "meta"):
            if g not in groups:
                raise ValueError(f"{path} has no {g!r} group (not a Diffusion Policy replay buffer); top-level "
                                 f"groups: {sorted(groups)}")
        data, meta_group = root["data"], root["meta"]
        available = sorted(data.array_keys())
        if "episode_ends" not in set(meta_group.array_keys()):
            raise ValueError(f"{path} has no meta/episode_ends; meta holds {sorted(meta_group.array_keys())}")
        ends = np.asarray(meta_group["episode_ends"][:])
        if ends.size == 0:
            raise ValueError(f"{path} holds no episodes (meta/episode_ends is empty)")
        for k in (*obs_keys, action_key):
            if k not in available:
                raise ValueError(f"{path}: data has no key {k!r}; available keys: {available}")
        actions = np.asarray(data[action_key][:])
        obs = {k: np.asarray(data[k][:]) for k in obs_keys}
        attrs = {k: _attr_to_python(v) for k, v in dict(root.attrs).items()}
    finally:
        if store is not None:
            store.close()
    n = int(ends[-1])
    for k, v in (*obs.items(), (action_key, actions)):
        if v.ndim == 0 or v.shape[0] != n:
            raise ValueError(f"{path}: data/{k} has shape {list(v.shape)} but meta/episode_ends[-1] = {n}; every "
                             "data array must have one row per step")
    return EpisodeStore(
        obs=obs,
        actions=actions,
        episode_ends=ends,
        obs_keys=obs_keys,
        metadata={"format": "dp_zarr", "path": str(path), "action_key": action_key, **attrs},
    )


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Where a dataset lives and which keys to read.

    path: a `.hdf5`/`.h5` RoboMimic-layout file or a `.zarr` / `.zarr.zip` DP replay buffer.
    obs_keys: observation keys, in state-vector order.
    action_key: None -> "actions" for HDF5, "action" for zarr.
    max_episodes: keep only the first episodes (None = all).
    """

    path: str
    obs_keys: tuple[str, ...]
    action_key: str | None = None
    max_episodes: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.path, (str, pathlib.Path)) or not str(self.path):
            raise ValueError(f"path must be a non-empty file path; got {self.path!r}")
        object.__setattr__(self, "path", str(self.path))
        object.__setattr__(self, "obs_keys", _check_keys_arg(self.obs_keys))
        if self.action_key is not None and (not isinstance(self.action_key, str) or not self.action_key):
            raise ValueError(f"action_key must be None or a non-empty string; got {self.action_key!r}")
        if self.max_episodes is not None and (isinstance(self.max_episodes, bool)
                                              or not isinstance(self.max_episodes, int) or self.max_episodes < 1):
            raise ValueError(f"max_episodes must be None or an integer >= 1; got {self.max_episodes!r}")
        _dataset_format(self.path)


def _dataset_format(path: str | pathlib.Path) -> str:
    name = str(path).rstrip("/").lower()
    if name.endswith((".hdf5", ".h5")):
        return "hdf5"
    if name.endswith((".zarr", ".zarr.zip")):
        return "zarr"
    raise ValueError(f"cannot tell the dataset format of {path!r}: path must end with .hdf5/.h5 (RoboMimic layout) "
                     "or .zarr/.zarr.zip (Diffusion Policy replay buffer)")


def load_dataset(
    path_or_config: str | pathlib.Path | DatasetConfig,
    obs_keys: Sequence[str] | None = None,
    action_key: str | None = None,
    max_episodes: int | None = None,
) -> EpisodeStore:
    """Read a dataset, choosing the importer from the file suffix.

    Either pass a DatasetConfig, or a path plus obs_keys (and optionally action_key, max_episodes).
    """
    if isinstance(path_or_config, DatasetConfig):
        if obs_keys is not None or action_key is not None or max_episodes is not None:
            raise ValueError("pass either a DatasetConfig or a path with keyword arguments, not both")
        cfg = path_or_config
    else:
        if obs_keys is None:
            raise ValueError("obs_keys is required when load_dataset is given a path")
        cfg = DatasetConfig(str(path_or_config), tuple(obs_keys) if not isinstance(obs_keys, str) else (obs_keys,),
                            action_key, max_episodes)
    if _dataset_format(cfg.path) == "hdf5":
        return from_robomimic_hdf5(cfg.path, cfg.obs_keys, cfg.action_key or "actions", cfg.max_episodes)
    store = from_zarr(cfg.path, cfg.obs_keys, cfg.action_key or "action")
    if cfg.max_episodes is not None and cfg.max_episodes < store.num_episodes:
        store = store.select_episodes(np.arange(cfg.max_episodes))
    return store
