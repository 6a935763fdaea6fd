"""The dataset on the device and a pure, jittable window sampler for the trainer's compiled step.

`to_device(store)` uploads an EpisodeStore once: the state vector [N, Do], image keys [N, ...],
actions [N, Da] and the window table (one unclamped start and the episode bounds per window, see
`secd_jax.data.windows`). `sample_batch` then draws a batch with gathers only, so it can run inside the
trainer's jitted / scanned step with no host round trip:

    batch = sample_batch(dataset, key, batch_size)      # {"obs": [B, n_obs, Do], "actions": [B, H, Da]}
                                                        # (+ "images": {key: [B, n_obs, ...]} if any)

Frame rule (t = 0..n_obs-1 for observations, 0..H-1 for actions; s the window's unclamped start,
[lo, hi] its episode's frames, o the temporal offset):

    staying obs keys (images)      clip(s + t,                    lo, hi)
    shifting obs keys (proprio)    clip(s + o + t,                lo, hi)
    actions                        clip(s + o + action_start + t, lo, hi)

The offset is drawn per sample, uniformly over {0, ..., min(max_offset, room)}, where room is how far
this window's start can move and still be a valid window of the same episode (DP's padding rule), so a
shifted window never leaves its episode and pads exactly like an unshifted one. max_offset = 0 (the
default, used for the state tasks) gives DP's SequenceSampler batches exactly.

Neighbour index (SECD's training-set neighbour positives): `build_neighbor_index(dataset, K)` finds,
once, each window's K nearest windows of OTHER episodes in the normalised state-vector history, and
from then on every batch also holds "neighbor_actions" [B, K, H, Da] and "neighbor_distance" [B, K].

Normalisation: fit on the TRAINING split's host arrays (`train_store.state_obs()`,
`train_store.actions`) with `secd_jax.normalizer.fit`, then `normalize_dataset` applies it once to the
device arrays, so the hot loop does no normalising.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax._validate import check_int
from secd_jax.data.episodes import EpisodeStore
from secd_jax.data.windows import build_window_table


@dataclasses.dataclass(frozen=True)
class DeviceDataset:
    """A pytree of device arrays plus static window settings.

    Data (leaves): obs [N, Do] state vector; images {key: [N, ...]}; actions [N, Da];
    window_start / window_lo / window_hi / window_room: [W] int32 (see module docstring).
    Static (treedef): horizon, n_obs_steps, n_action_steps; obs_keys / obs_dims (the state-vector
    parts) with obs_shift (True = the key shifts with the actions under the temporal offset);
    image_keys with image_shift.
    Optional (leaves, None until `build_neighbor_index`): neighbor_window [W, K] int32, each window's K
    nearest windows of other episodes, nearest first; neighbor_distance [W, K] float32 their distances.
    """

    obs: jax.Array
    images: dict[str, jax.Array]
    actions: jax.Array
    window_start: jax.Array
    window_lo: jax.Array
    window_hi: jax.Array
    window_room: jax.Array
    horizon: int
    n_obs_steps: int
    n_action_steps: int
    obs_keys: tuple[str, ...]
    obs_dims: tuple[int, ...]
    obs_shift: tuple[bool, ...]
    image_keys: tuple[str, ...]
    image_shift: tuple[bool, ...]
    neighbor_window: jax.Array | None = None
    neighbor_distance: jax.Array | None = None

    @property
    def num_windows(self) -> int:
        return int(self.window_start.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.actions.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def num_neighbors(self) -> int:
        """K of the neighbour index (0 = none built)."""
        return 0 if self.neighbor_window is None else int(self.neighbor_window.shape[1])


jax.tree_util.register_dataclass(
    DeviceDataset,
    data_fields=["obs", "images", "actions", "window_start", "window_lo", "window_hi", "window_room",
                 "neighbor_window", "neighbor_distance"],
    meta_fields=["horizon", "n_obs_steps", "n_action_steps", "obs_keys", "obs_dims", "obs_shift",
                 "image_keys", "image_shift"],
)


def to_device(
    store: EpisodeStore,
    *,
    horizon: int = 16,
    n_obs_steps: int = 2,
    n_action_steps: int = 8,
    stay_keys: Sequence[str] | None = None,
    dtype: Any = jnp.float32,
    device: Any = None,
) -> DeviceDataset:
    """Upload a store (normally one split of it) and its window table.

    stay_keys: obs keys that do NOT shift under the temporal offset; None = the image keys (rank >= 3),
      so images stay while proprioception and actions shift together (the SECD paper's temporal offset).
    dtype: float dtype of the state vector and actions (images keep their own dtype, e.g. uint8).
    device: a jax.Device or Sharding for jax.device_put (None = default device).
    Raises ValueError if no episode is long enough to give a window.
    """
    horizon = check_int("horizon", horizon, min_value=1)
    n_obs_steps = check_int("n_obs_steps", n_obs_steps, min_value=1, max_value=horizon)
    n_action_steps = check_int("n_action_steps", n_action_steps, min_value=1, max_value=horizon)
    if n_obs_steps - 1 + n_action_steps > horizon:
        raise ValueError(f"n_obs_steps - 1 + n_action_steps must be <= horizon = {horizon} (the executed actions "
                         f"must fit in the plan); got n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps}")
    image_keys = store.image_keys
    if stay_keys is None:
        stay = set(image_keys)
    else:
        stay_keys = (stay_keys,) if isinstance(stay_keys, str) else tuple(stay_keys)
        unknown = [k for k in stay_keys if k not in store.obs]
        if unknown:
            raise ValueError(f"stay_keys names unknown obs keys {unknown}; the store has {list(store.obs_keys)}")
        stay = set(stay_keys)
    table = build_window_table(store.episode_ends, horizon, n_obs_steps, n_action_steps)
    if table.num_windows == 0:
        need = horizon - table.pad_before - table.pad_after
        raise ValueError(f"no training windows: every episode is shorter than horizon - pad_before - pad_after = "
                         f"{need} frames (longest episode: {int(store.episode_lengths.max())})")
    if store.num_frames >= np.iinfo(np.int32).max:
        raise ValueError(f"too many frames for int32 indices: {store.num_frames}")
    put = lambda x: jax.device_put(x, device)  # noqa: E731
    low = store.low_dim_keys
    return DeviceDataset(
        obs=put(jnp.asarray(store.state_obs(np.float64), dtype=dtype)),
        images={k: put(jnp.asarray(store.obs[k])) for k in image_keys},
        actions=put(jnp.asarray(store.actions, dtype=dtype)),
        window_start=put(jnp.asarray(table.start, jnp.int32)),
        window_lo=put(jnp.asarray(table.lo, jnp.int32)),
        window_hi=put(jnp.asarray(table.hi, jnp.int32)),
        window_room=put(jnp.asarray(table.room, jnp.int32)),
        horizon=horizon,
        n_obs_steps=n_obs_steps,
        n_action_steps=n_action_steps,
        obs_keys=low,
        obs_dims=store.obs_dims,
        obs_shift=tuple(k not in stay for k in low),
        image_keys=image_keys,
        image_shift=tuple(k not in stay for k in image_keys),
    )


def _settings(dataset: DeviceDataset, n_obs_steps: int | None, horizon: int | None) -> tuple[int, int]:
    # The window table was built for one (horizon, n_obs_steps); other values would silently change
    # which starts are valid, so they must match.
    if n_obs_steps is not None and n_obs_steps != dataset.n_obs_steps:
        raise ValueError(f"n_obs_steps = {n_obs_steps} but the dataset's windows were built for "
                         f"{dataset.n_obs_steps}; rebuild it with to_device(..., n_obs_steps={n_obs_steps})")
    if horizon is not None and horizon != dataset.horizon:
        raise ValueError(f"horizon = {horizon} but the dataset's windows were built for {dataset.horizon}; "
                         f"rebuild it with to_device(..., horizon={horizon})")
    return dataset.n_obs_steps, dataset.horizon


def draw_offsets(dataset: DeviceDataset, window_ids: jax.Array, key: jax.Array, max_offset: int = 0) -> jax.Array:
    """[B] int32 temporal offsets, uniform over {0, ..., min(max_offset, room[window])}.

    window_ids: [B] int window indices. max_offset: static Python int >= 0 (0 -> all zeros, no RNG use).
    """
    max_offset = check_int("max_offset", max_offset, min_value=0)
    window_ids = jnp.asarray(window_ids)
    if max_offset == 0:
        return jnp.zeros(window_ids.shape, jnp.int32)
    bound = jnp.minimum(dataset.window_room[window_ids], max_offset)
    return jax.random.randint(key, window_ids.shape, 0, bound + 1, dtype=jnp.int32)


def gather_windows(
    dataset: DeviceDataset,
    window_ids: jax.Array,
    offsets: jax.Array | None = None,
    *,
    action_start: int = 0,
) -> dict[str, Any]:
    """The batch of the given windows and offsets (pure gather).

    window_ids: [B] int; offsets: [B] int in [0, room] (None = 0). action_start: static, where the
    action chunk starts relative to the (shifted) first obs frame; 0 = DP (actions are the whole
    window), n_obs_steps - 1 = the chunk begins at the last proprioceptive step.
    Returns {"obs": [B, n_obs, Do], "actions": [B, H, Da]}, "images": {key: [B, n_obs, ...]} when
    the dataset has image keys, and "neighbor_actions" [B, K, H, Da] / "neighbor_distance" [B, K] when
    it has a neighbour index (`build_neighbor_index`).
    """
    n_obs, horizon = dataset.n_obs_steps, dataset.horizon
    action_start = check_int("action_start", action_start, min_value=0, max_value=n_obs - 1)
    window_ids = jnp.asarray(window_ids, jnp.int32)
    start = dataset.window_start[window_ids][:, None]                         # [B, 1]
    lo = dataset.window_lo[window_ids][:, None]
    hi = dataset.window_hi[window_ids][:, None]
    shifted = start if offsets is None else start + jnp.asarray(offsets, jnp.int32)[:, None]
    t_obs = jnp.arange(n_obs, dtype=jnp.int32)[None, :]
    t_act = jnp.arange(horizon, dtype=jnp.int32)[None, :]
    idx_stay = jnp.clip(start + t_obs, lo, hi)                                # [B, n_obs]
    idx_shift = jnp.clip(shifted + t_obs, lo, hi)                             # [B, n_obs]
    idx_act = jnp.clip(shifted + action_start + t_act, lo, hi)                # [B, H]

    shift_cols = np.repeat(np.asarray(dataset.obs_shift, bool), np.asarray(dataset.obs_dims, int))
    if shift_cols.all():
        obs = dataset.obs[idx_shift]
    elif not shift_cols.any():
        obs = dataset.obs[idx_stay]
    else:
        # Two gathers and a static per-column select: cheap for low-dim vectors, and keeps one flat array.
        obs = jnp.where(jnp.asarray(shift_cols), dataset.obs[idx_shift], dataset.obs[idx_stay])
    batch: dict[str, Any] = {"obs": obs, "actions": dataset.actions[idx_act]}
    if dataset.neighbor_window is not None:
        # Each neighbour window is read as the anchor is: moved by the anchor's offset (at most its own
        # room, so it stays a window of its episode), its chunk from the same action_start.
        nbr = dataset.neighbor_window[window_ids]                                  # [B, K]
        n_start = dataset.window_start[nbr]
        if offsets is not None:
            n_start = n_start + jnp.minimum(jnp.asarray(offsets, jnp.int32)[:, None], dataset.window_room[nbr])
        n_idx = jnp.clip(n_start[..., None] + action_start + t_act[None], dataset.window_lo[nbr][..., None],
                         dataset.window_hi[nbr][..., None])                         # [B, K, H]
        batch["neighbor_actions"] = dataset.actions[n_idx]                          # [B, K, H, Da]
        batch["neighbor_distance"] = dataset.neighbor_distance[window_ids]         # [B, K]
    if dataset.image_keys:
        batch["images"] = {k: dataset.images[k][idx_shift if s else idx_stay]
                           for k, s in zip(dataset.image_keys, dataset.image_shift)}
    return batch


def gather_batch(
    dataset: DeviceDataset,
    window_ids: jax.Array,
    key: jax.Array,
    *,
    max_offset: int = 0,
    action_start: int = 0,
) -> dict[str, Any]:
    """gather_windows with offsets drawn by draw_offsets (for epoch-ordered window ids)."""
    return gather_windows(dataset, window_ids, draw_offsets(dataset, window_ids, key, max_offset),
                          action_start=action_start)


def sample_indices(dataset: DeviceDataset, key: jax.Array, batch_size: int, *, max_offset: int = 0):
    """(window_ids [B], offsets [B]) int32: windows uniform with replacement, then offsets."""
    batch_size = check_int("batch_size", batch_size, min_value=1)
    k_win, k_off = jax.random.split(key)
    window_ids = jax.random.randint(k_win, (batch_size,), 0, dataset.num_windows, dtype=jnp.int32)
    return window_ids, draw_offsets(dataset, window_ids, k_off, max_offset)


def sample_batch(
    dataset: DeviceDataset,
    key: jax.Array,
    batch_size: int,
    *,
    n_obs_steps: int | None = None,
    horizon: int | None = None,
    max_offset: int = 0,
    action_start: int = 0,
) -> dict[str, Any]:
    """A random batch: {"obs": [B, n_obs, Do], "actions": [B, H, Da]} (+ "images" if any, + the
    neighbour keys of `gather_windows` if the dataset has an index).

    Pure and jittable (batch_size, n_obs_steps, horizon, max_offset, action_start are static); windows
    are drawn uniformly with replacement. n_obs_steps / horizon default to, and must equal, the values
    the dataset's windows were built with.
    """
    _settings(dataset, n_obs_steps, horizon)
    window_ids, offsets = sample_indices(dataset, key, batch_size, max_offset=max_offset)
    return gather_windows(dataset, window_ids, offsets, action_start=action_start)


def epoch_window_ids(key: jax.Array, num_windows: int, batch_size: int) -> jax.Array:
    """[S, B] int32 window ids of one shuffled epoch, S = ceil(num_windows / batch_size).

    Every window appears once; to keep the last batch full-size (static shapes) it is completed by
    wrapping around to the start of the same permutation (DP's loader has drop_last=False and a short
    last batch instead).
    """
    num_windows = check_int("num_windows", num_windows, min_value=1)
    batch_size = check_int("batch_size", batch_size, min_value=1)
    steps = -(-num_windows // batch_size)
    perm = jax.random.permutation(key, num_windows).astype(jnp.int32)
    return perm[jnp.arange(steps * batch_size) % num_windows].reshape(steps, batch_size)


def window_features(dataset: DeviceDataset) -> jax.Array:
    """`[W, n_obs * Do]` each window's state-vector history at offset 0, flattened (oldest step first):
    the points `build_neighbor_index` measures distances between, as the batch's obs flattened are
    (SECDConfig.positive_space='obs')."""
    ids = jnp.arange(dataset.num_windows, dtype=jnp.int32)
    # the state vector alone: neither the images nor an earlier index are gathered for every window
    state_only = dataclasses.replace(dataset, images={}, image_keys=(), image_shift=(), neighbor_window=None,
                                     neighbor_distance=None)
    return gather_windows(state_only, ids)["obs"].reshape(dataset.num_windows, -1).astype(jnp.float32)


def _nearest_of_other_episodes(feats, sq, lo, q, k: int, candidates: int):
    """q [b] window ids -> ([b, K] ids, [b, K] distances) of their K nearest windows of other episodes
    (episodes told apart by their first frame `lo`), nearest first.

    The expansion |q|^2 + |x|^2 - 2 q.x (full float32 matmul precision: the GPU's default TF32 would
    round the inputs to 10 bits and pick other neighbours) shortlists `candidates` >= K windows; their
    exact distances pick the K."""
    prod = jnp.matmul(feats[q], feats.T, precision=jax.lax.Precision.HIGHEST)
    d2 = sq[q][:, None] + sq[None, :] - 2.0 * prod                              # [b, W]
    d2 = jnp.where(lo[q][:, None] == lo[None, :], jnp.inf, d2)
    neg, ids = jax.lax.top_k(-d2, candidates)
    dist = jnp.linalg.norm(feats[ids] - feats[q][:, None], axis=-1)
    dist = jnp.where(jnp.isinf(neg), jnp.inf, dist)  # a shortlist longer than the other episodes' windows
    order = jnp.argsort(dist, axis=-1, stable=True)[:, :k]
    return jnp.take_along_axis(ids, order, -1).astype(jnp.int32), jnp.take_along_axis(dist, order, -1)


def build_neighbor_index(dataset: DeviceDataset, num_neighbors: int, *, block: int = 512, log=None) -> DeviceDataset:
    """The dataset with each window's `num_neighbors` nearest windows of OTHER episodes, found once.

    Distances are Euclidean between `window_features` (normalise the dataset first, `normalize_dataset`:
    the trainer's space). Windows of the window's own episode are left out: the nearest of those are its
    own next and previous steps, whose chunks are its own shifted by a step, while the point of
    neighbour positives is how other demonstrations acted in a like situation. Brute force on the
    device, `block` query windows at a time (memory `block * W` floats), O(W^2 F) work, run once per
    training run: the 2500-demo Cup Place set's 107k windows (F = 44) took 69 s on a 2-core CPU.
    The features are centred first and a shortlist of 4K by the matmul expansion is re-ranked by exact
    distances, so rounding in the expansion does not change the K chosen.

    Returns `dataclasses.replace(dataset, neighbor_window [W, K] int32, neighbor_distance [W, K] float32)`,
    nearest first. Raises ValueError if fewer than K windows belong to other episodes than some window's.
    """
    k = check_int("num_neighbors", num_neighbors, min_value=1)
    block = check_int("block", block, min_value=1)
    w = dataset.num_windows
    episode = np.asarray(jax.device_get(dataset.window_lo))
    _, counts = np.unique(episode, return_counts=True)
    if w - counts.max() < k:
        raise ValueError(f"num_neighbors = {k} but the largest episode's windows have only {w - int(counts.max())} "
                         f"windows of other episodes ({w} windows in {len(counts)} episodes)")
    feats = window_features(dataset)                                              # [W, F]
    feats = feats - jnp.mean(feats, axis=0)  # distances unchanged; smaller |x|^2 terms to cancel
    sq = jnp.sum(feats**2, axis=-1)
    candidates = min(4 * k, w)
    n_blocks = -(-w // block)
    pad = n_blocks * block - w
    q_ids = jnp.pad(jnp.arange(w, dtype=jnp.int32), (0, pad)).reshape(n_blocks, block)
    search = jax.jit(_nearest_of_other_episodes, static_argnums=(4, 5))  # the arrays are arguments, not constants
    ids, dists = [], []
    for i in range(n_blocks):
        a, b = search(feats, sq, dataset.window_lo, q_ids[i], k, candidates)
        ids.append(a)
        dists.append(b)
        if log is not None and (i + 1) % max(1, n_blocks // 10) == 0:
            log(f"neighbour index: {min((i + 1) * block, w)} / {w} windows")
    ids = jnp.concatenate(ids)[:w]
    dists = jnp.concatenate(dists)[:w].astype(jnp.float32)
    return dataclasses.replace(dataset, neighbor_window=ids, neighbor_distance=dists)


def normalize_dataset(dataset: DeviceDataset, obs_norm: Any = None, action_norm: Any = None) -> DeviceDataset:
    """Apply `secd_jax.normalizer.normalize` once to the state vector and the actions.

    obs_norm / action_norm: normaliser params fitted on the TRAINING split's host arrays
    (`train_store.state_obs()`, `train_store.actions`); None leaves that array unchanged. Images are
    left to the encoder. Use the same params for the validation dataset.
    """
    from secd_jax import normalizer

    obs, actions = dataset.obs, dataset.actions
    if obs_norm is not None and dataset.neighbor_window is not None:
        raise ValueError("the dataset already has a neighbour index, found in its unnormalised observations: "
                         "normalise first, then build_neighbor_index")
    if obs_norm is not None:
        obs = jnp.asarray(normalizer.normalize(obs_norm, obs), obs.dtype)
    if action_norm is not None:
        actions = jnp.asarray(normalizer.normalize(action_norm, actions), actions.dtype)
    return dataclasses.replace(dataset, obs=obs, actions=actions)
