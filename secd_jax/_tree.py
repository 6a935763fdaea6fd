"""Pytree key paths as strings: the one spelling of a leaf's name, shared by the optimiser's masks
(`optim.leaf_paths`) and the checkpoint's array names (`checkpoint.flatten`), so a path that selects a
parameter for weight decay is the same string it is saved under ('unet/down/0/conv/w')."""

from __future__ import annotations

from typing import Any, Sequence


def key_name(entry: Any) -> str:
    """One key-path entry (DictKey, GetAttrKey, SequenceKey, FlattenedIndexKey) -> its plain name."""
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def key_names(path: Sequence[Any]) -> tuple[str, ...]:
    """A `tree_flatten_with_path` path -> the tuple of its entries' names."""
    return tuple(key_name(e) for e in path)


def path_str(path: Sequence[Any]) -> str:
    """A `tree_flatten_with_path` path -> 'a/b/0'."""
    return "/".join(key_names(path))
