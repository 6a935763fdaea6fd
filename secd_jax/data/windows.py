"""Training windows over concatenated episodes (Diffusion Policy's SequenceSampler semantics).

A window is `horizon` consecutive frames of one episode. Its start, relative to the episode, runs over
`-pad_before ... L - horizon + pad_after` (L = episode length), with pad_before = n_obs_steps - 1 and
pad_after = n_action_steps - 1 (each clamped to horizon - 1), exactly as DP's `create_indices`. Frames
that fall outside the episode repeat its first/last frame. So frame t of a window with global start s
(s may lie before the episode's first frame) is

    clip(s + t, episode_first_frame, episode_last_frame)        (t = 0 .. horizon-1)

which is what `WindowTable` stores: one unclamped start and the episode bounds per window, O(W)
instead of DP's padded copies. An episode has windows iff L >= horizon - pad_before - pad_after
(8 frames for horizon 16, n_obs 2, n_action 8); shorter episodes contribute no window, as in DP.

Temporal-offset augmentation (the SECD paper's training settings): a window may be shifted by o >= 0 frames for the
keys that shift (proprioception, actions) while the others (images) stay. `room` is the largest o for
which s + o is still a valid window start of the same episode (room = L - horizon + pad_after - s_rel),
so a shifted window obeys the same padding rule as an unshifted one and never leaves its episode.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from secd_jax._validate import check_int


def _pads(horizon: int, pad_before: int, pad_after: int) -> tuple[int, int]:
    # DP clamps both pads to [0, sequence_length - 1].
    return min(max(pad_before, 0), horizon - 1), min(max(pad_after, 0), horizon - 1)


def _episode_mask(episode_ends: np.ndarray, episode_mask: np.ndarray | None) -> np.ndarray:
    if episode_mask is None:
        return np.ones(episode_ends.shape, dtype=bool)
    mask = np.asarray(episode_mask, dtype=bool)
    if mask.shape != episode_ends.shape:
        raise ValueError(f"episode_mask must have shape [E] = {list(episode_ends.shape)}; got {list(mask.shape)}")
    return mask


def create_indices(
    episode_ends: np.ndarray,
    sequence_length: int,
    episode_mask: np.ndarray | None = None,
    pad_before: int = 0,
    pad_after: int = 0,
) -> np.ndarray:
    """DP's `create_indices`: [W, 4] int64 rows (buffer_start, buffer_end, sample_start, sample_end).

    Window w copies buffer frames [buffer_start, buffer_end) into sample slots [sample_start,
    sample_end) of a `sequence_length` sequence; slots before/after are filled with the first/last
    copied frame. episode_ends: [E] cumulative; episode_mask: [E] bool, False skips the episode.
    """
    ends = np.asarray(episode_ends, dtype=np.int64)
    sequence_length = check_int("sequence_length", sequence_length, min_value=1)
    mask = _episode_mask(ends, episode_mask)
    pad_before, pad_after = _pads(sequence_length, pad_before, pad_after)
    rows = []
    for i in range(ends.shape[0]):
        if not mask[i]:
            continue
        start = 0 if i == 0 else int(ends[i - 1])
        length = int(ends[i]) - start
        idx = np.arange(-pad_before, length - sequence_length + pad_after + 1, dtype=np.int64)
        if idx.size == 0:
            continue
        buffer_start = np.maximum(idx, 0) + start
        buffer_end = np.minimum(idx + sequence_length, length) + start
        sample_start = buffer_start - (idx + start)
        sample_end = sequence_length - ((idx + sequence_length + start) - buffer_end)
        rows.append(np.stack([buffer_start, buffer_end, sample_start, sample_end], axis=1))
    if not rows:
        return np.zeros((0, 4), dtype=np.int64)
    return np.concatenate(rows, axis=0)


@dataclasses.dataclass(frozen=True, eq=False)
class WindowTable:
    """Host index table of W windows (all int64 [W]).

    start: global index of the window's first frame, unclamped (may precede the episode by up to
      pad_before frames). lo / hi: the episode's first / last (inclusive) global frame.
    room: how many frames the start may move forward and remain a valid window of the same episode
      (bounds the temporal offset). episode: the window's episode index in the store.
    """

    start: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    room: np.ndarray
    episode: np.ndarray
    horizon: int
    pad_before: int
    pad_after: int

    @property
    def num_windows(self) -> int:
        return int(self.start.shape[0])


def build_window_table(
    episode_ends: np.ndarray,
    horizon: int = 16,
    n_obs_steps: int = 2,
    n_action_steps: int = 8,
    episode_mask: np.ndarray | None = None,
) -> WindowTable:
    """The windows of DP's SequenceSampler with pad_before = n_obs_steps-1, pad_after = n_action_steps-1."""
    horizon = check_int("horizon", horizon, min_value=1)
    n_obs_steps = check_int("n_obs_steps", n_obs_steps, min_value=1, max_value=horizon)
    n_action_steps = check_int("n_action_steps", n_action_steps, min_value=1, max_value=horizon)
    ends = np.asarray(episode_ends, dtype=np.int64)
    mask = _episode_mask(ends, episode_mask)
    pad_before, pad_after = _pads(horizon, n_obs_steps - 1, n_action_steps - 1)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("start", "lo", "hi", "room", "episode")}
    for i in np.flatnonzero(mask):
        first = 0 if i == 0 else int(ends[i - 1])
        length = int(ends[i]) - first
        max_start = length - horizon + pad_after
        rel = np.arange(-pad_before, max_start + 1, dtype=np.int64)
        parts["start"].append(first + rel)
        parts["lo"].append(np.full(rel.shape, first, np.int64))
        parts["hi"].append(np.full(rel.shape, first + length - 1, np.int64))
        parts["room"].append(max_start - rel)
        parts["episode"].append(np.full(rel.shape, i, np.int64))
    arrays = {k: (np.concatenate(v) if v else np.zeros((0,), np.int64)) for k, v in parts.items()}
    return WindowTable(**arrays, horizon=horizon, pad_before=pad_before, pad_after=pad_after)


def window_frame_indices(
    table: WindowTable,
    length: int | None = None,
    offsets: np.ndarray | int = 0,
    shift: int = 0,
) -> np.ndarray:
    """[W, length] global frame indices clip(start + offset + shift + t, lo, hi), t = 0..length-1.

    length defaults to the table's horizon; offsets: scalar or [W] per-window temporal offset (must
    lie in [0, room]); shift: a constant extra start (e.g. actions starting at the last obs step).
    """
    length = table.horizon if length is None else check_int("length", length, min_value=1)
    offsets = np.broadcast_to(np.asarray(offsets, dtype=np.int64), table.start.shape)
    if np.any(offsets < 0) or np.any(offsets > table.room):
        raise ValueError("offsets must lie in [0, room] per window (room bounds the offset by the episode)")
    t = np.arange(length, dtype=np.int64)
    idx = (table.start + offsets + shift)[:, None] + t[None, :]
    return np.clip(idx, table.lo[:, None], table.hi[:, None])
