"""Deterministic episode-level train/validation split (Diffusion Policy's get_val_mask).

The split is over whole episodes, so no validation window shares a frame with a training episode.
Diffusion Policy's setting: 2% of episodes (at least 1), rng seed 42.
"""

from __future__ import annotations

import numpy as np

from secd_jax._validate import check_float, check_int


def get_val_mask(n_episodes: int, val_ratio: float = 0.02, seed: int = 42) -> np.ndarray:
    """[E] bool, True for validation episodes; DP's `get_val_mask` bit for bit.

    n_val = min(max(1, round(E * val_ratio)), E - 1) episodes drawn without replacement by
    np.random.default_rng(seed).choice; val_ratio <= 0 gives no validation episode, and a single
    episode is always kept for training (so E = 1 has no validation episode, as in DP).
    """
    n_episodes = check_int("n_episodes", n_episodes, min_value=1)
    val_ratio = check_float("val_ratio", val_ratio, low=0.0, high=1.0, high_inclusive=False)
    seed = check_int("seed", seed, min_value=0)
    val_mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio <= 0:
        return val_mask
    n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    rng = np.random.default_rng(seed=seed)
    val_mask[rng.choice(n_episodes, size=n_val, replace=False)] = True
    return val_mask


def downsample_mask(mask: np.ndarray, max_n: int | None, seed: int = 42) -> np.ndarray:
    """DP's `downsample_mask`: keep at most max_n of the True entries, chosen by default_rng(seed)."""
    mask = np.asarray(mask, dtype=bool)
    if max_n is None or int(mask.sum()) <= max_n:
        return mask.copy()
    max_n = check_int("max_n", max_n, min_value=1)
    current = np.flatnonzero(mask)
    rng = np.random.default_rng(seed=seed)
    keep = current[rng.choice(len(current), size=max_n, replace=False)]
    out = np.zeros_like(mask)
    out[keep] = True
    return out


def split_episodes(
    n_episodes: int,
    val_ratio: float = 0.02,
    seed: int = 42,
    max_train_episodes: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx [E_train], val_idx [E_val]) sorted int64 episode indices, disjoint.

    Validation episodes come from get_val_mask; the remaining ones are the training set, optionally
    sub-sampled to max_train_episodes with DP's downsample_mask (same seed).
    """
    val = get_val_mask(n_episodes, val_ratio, seed)
    train = downsample_mask(~val, max_train_episodes, seed)
    return np.flatnonzero(train).astype(np.int64), np.flatnonzero(val).astype(np.int64)


def split_store(store, val_ratio: float = 0.02, seed: int = 42, max_train_episodes: int | None = None):
    """(train_store, val_store or None) EpisodeStores; val_store is None when no episode is held out.

    Fit normalisers on train_store only (e.g. `normalizer.fit(train_store.state_obs(), mode)`).
    """
    train_idx, val_idx = split_episodes(store.num_episodes, val_ratio, seed, max_train_episodes)
    val_store = store.select_episodes(val_idx) if val_idx.size else None
    return store.select_episodes(train_idx), val_store
