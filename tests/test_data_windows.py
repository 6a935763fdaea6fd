"""Window index table vs Diffusion Policy's SequenceSampler (naive Python references) and the split."""

from __future__ import annotations

import numpy as np
import pytest

from secd_jax.data.split import downsample_mask, get_val_mask, split_episodes
from secd_jax.data.windows import build_window_table, create_indices, window_frame_indices


def _dp_create_indices(episode_ends, sequence_length, episode_mask, pad_before, pad_after):
    """DP's numba `create_indices`, transcribed loop for loop."""
    pad_before = min(max(pad_before, 0), sequence_length - 1)
    pad_after = min(max(pad_after, 0), sequence_length - 1)
    indices = []
    for i in range(len(episode_ends)):
        if not episode_mask[i]:
            continue
        start_idx = 0 if i == 0 else episode_ends[i - 1]
        end_idx = episode_ends[i]
        episode_length = end_idx - start_idx
        min_start = -pad_before
        max_start = episode_length - sequence_length + pad_after
        for idx in range(min_start, max_start + 1):
            buffer_start_idx = max(idx, 0) + start_idx
            buffer_end_idx = min(idx + sequence_length, episode_length) + start_idx
            start_offset = buffer_start_idx - (idx + start_idx)
            end_offset = (idx + sequence_length + start_idx) - buffer_end_idx
            indices.append([buffer_start_idx, buffer_end_idx, start_offset, sequence_length - end_offset])
    return np.array(indices, dtype=np.int64).reshape(-1, 4)


def _dp_sample_sequence(data, row, sequence_length):
    """DP's SequenceSampler.sample_sequence for one key: copy, then repeat the first/last frame."""
    buffer_start, buffer_end, sample_start, sample_end = row
    sample = data[buffer_start:buffer_end]
    out = np.zeros((sequence_length,) + data.shape[1:], dtype=data.dtype)
    out[:sample_start] = sample[0]
    out[sample_end:] = sample[-1]
    out[sample_start:sample_end] = sample
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_create_indices_matches_dp_reference_random_lengths(seed):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 40, size=12)
    ends = np.cumsum(lengths)
    mask = rng.random(12) < 0.8
    for horizon, pb, pa in [(16, 1, 7), (16, 0, 0), (4, 3, 3), (10, 20, -2), (1, 0, 0)]:
        want = _dp_create_indices(ends, horizon, mask, pb, pa)
        got = create_indices(ends, horizon, mask, pb, pa)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("seed", [0, 1])
def test_window_table_frames_equal_dp_padded_sequences(seed):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 30, size=10)
    ends = np.cumsum(lengths)
    data = rng.normal(size=(int(ends[-1]), 3))
    for horizon, n_obs, n_act in [(16, 2, 8), (8, 1, 8), (6, 3, 2)]:
        table = build_window_table(ends, horizon, n_obs, n_act)
        rows = _dp_create_indices(ends, horizon, np.ones(10, bool), n_obs - 1, n_act - 1)
        assert table.num_windows == rows.shape[0]
        frames = window_frame_indices(table)
        for w, row in enumerate(rows):
            np.testing.assert_array_equal(data[frames[w]], _dp_sample_sequence(data, row, horizon))
        # Every frame index stays inside the window's own episode.
        ep_of_frame = np.searchsorted(ends, frames, side="right")
        np.testing.assert_array_equal(ep_of_frame, np.broadcast_to(table.episode[:, None], frames.shape))


def test_short_episodes_and_padded_ends():
    # horizon 16, n_obs 2, n_action 8: an episode has windows iff L >= 16 - 1 - 7 = 8, as in DP.
    lengths = [7, 8, 12, 30]
    ends = np.cumsum(lengths)
    table = build_window_table(ends, 16, 2, 8)
    counts = np.bincount(table.episode, minlength=4)
    np.testing.assert_array_equal(counts, [0, 1, 5, 23])  # L - 16 + 7 + 1 + 1 windows
    frames = window_frame_indices(table)
    first8 = frames[table.episode == 1][0]
    # The one window of the 8-frame episode: frame 0 repeated once before, last frame 7 times after.
    np.testing.assert_array_equal(first8 - ends[0], [0] + list(range(8)) + [7] * 7)
    ep3 = frames[table.episode == 3]
    np.testing.assert_array_equal(ep3[0] - ends[2], [0] + list(range(15)))                 # pad_before = 1
    np.testing.assert_array_equal(ep3[-1] - ends[2], list(range(21, 30)) + [29] * 7)       # pad_after = 7
    # room: the last window of each episode cannot move, the first can move to the last start.
    assert table.room[table.episode == 3][-1] == 0 and table.room[table.episode == 3][0] == 22


def test_offsets_stay_inside_episode_and_remain_valid_windows():
    rng = np.random.default_rng(3)
    lengths = rng.integers(8, 25, size=8)
    ends = np.cumsum(lengths)
    table = build_window_table(ends, 16, 2, 8)
    valid_starts = set(table.start.tolist())
    for max_offset in (1, 4, 50):
        offsets = np.minimum(table.room, max_offset)  # the largest offset each window may take
        frames = window_frame_indices(table, offsets=offsets)
        assert np.all(frames >= table.lo[:, None]) and np.all(frames <= table.hi[:, None])
        # A maximally shifted window is itself one of DP's windows of the same episode.
        assert set((table.start + offsets).tolist()) <= valid_starts
        # Near the end of an episode the offset shrinks to zero.
        assert np.all(offsets[table.room == 0] == 0)
    with pytest.raises(ValueError, match="room"):
        window_frame_indices(table, offsets=table.room + 1)


def test_window_table_validates_arguments():
    with pytest.raises(ValueError, match="n_obs_steps"):
        build_window_table(np.array([10]), horizon=4, n_obs_steps=5)
    with pytest.raises(ValueError, match="episode_mask"):
        build_window_table(np.array([10, 20]), episode_mask=np.ones(3, bool))


def test_val_mask_matches_dp_and_is_deterministic():
    for n in (1, 2, 10, 49, 200, 1000):
        mask = get_val_mask(n, 0.02, 42)
        # DP: n_val = min(max(1, round(n * ratio)), n - 1), drawn by default_rng(seed).choice.
        n_val = min(max(1, round(n * 0.02)), n - 1)
        want = np.zeros(n, bool)
        want[np.random.default_rng(42).choice(n, size=n_val, replace=False)] = True
        np.testing.assert_array_equal(mask, want)
        np.testing.assert_array_equal(mask, get_val_mask(n, 0.02, 42))
    assert get_val_mask(200).sum() == 4 and get_val_mask(10).sum() == 1 and get_val_mask(1).sum() == 0
    assert not get_val_mask(50, 0.0).any()
    assert not np.array_equal(get_val_mask(200, 0.02, 42), get_val_mask(200, 0.02, 43))
    with pytest.raises(ValueError, match="val_ratio"):
        get_val_mask(10, 1.5)


def test_split_episodes_disjoint_and_downsampled():
    train, val = split_episodes(300, 0.02, 42)
    assert len(val) == 6 and len(train) == 294
    assert not set(train) & set(val) and sorted(set(train) | set(val)) == list(range(300))
    t2, v2 = split_episodes(300, 0.02, 42, max_train_episodes=50)
    np.testing.assert_array_equal(v2, val)
    assert len(t2) == 50 and set(t2) <= set(train)
    np.testing.assert_array_equal(split_episodes(300, 0.02, 42, 50)[0], t2)
    np.testing.assert_array_equal(downsample_mask(np.ones(5, bool), None), np.ones(5, bool))
