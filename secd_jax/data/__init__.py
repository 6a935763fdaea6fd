"""Demonstration data: episode storage and importers, DP-style windows, the split, the device sampler.

dataset file -> EpisodeStore (episodes.py) -> split_store (split.py) -> to_device + window table
(windows.py, sampler.py) -> sample_batch inside the trainer's jitted step.
"""

from secd_jax.data.episodes import DatasetConfig, EpisodeStore, from_robomimic_hdf5, from_zarr, load_dataset
from secd_jax.data.sampler import (
    DeviceDataset,
    build_neighbor_index,
    draw_offsets,
    epoch_window_ids,
    gather_batch,
    gather_windows,
    normalize_dataset,
    sample_batch,
    sample_indices,
    to_device,
    window_features,
)
from secd_jax.data.split import downsample_mask, get_val_mask, split_episodes, split_store
from secd_jax.data.windows import WindowTable, build_window_table, create_indices, window_frame_indices

__all__ = [
    "DatasetConfig", "EpisodeStore", "from_robomimic_hdf5", "from_zarr", "load_dataset",
    "DeviceDataset", "build_neighbor_index", "draw_offsets", "epoch_window_ids", "gather_batch", "gather_windows", "normalize_dataset",
    "sample_batch", "sample_indices", "to_device", "window_features",
    "downsample_mask", "get_val_mask", "split_episodes", "split_store",
    "WindowTable", "build_window_table", "create_indices", "window_frame_indices",
]
