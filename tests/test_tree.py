"""Key paths as strings: every key kind jax produces gets its plain name, and the optimiser's leaf
paths are the checkpoint's array names split at '/'."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from secd_jax import _tree, checkpoint, optim


class Pair(NamedTuple):
    w: jax.Array
    b: jax.Array


def test_every_key_kind_has_its_plain_name_and_both_users_agree():
    tree = {"unet": [Pair(jnp.zeros(2), jnp.ones(1)), {"scale": jnp.zeros(())}]}
    paths = [_tree.path_str(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]
    assert paths == ["unet/0/w", "unet/0/b", "unet/1/scale"]
    assert list(checkpoint.flatten(tree)) == paths
    assert ["/".join(p) for p in optim.leaf_paths(tree)] == paths
