"""A parameter tree as a few flat buffers: AdamW, EMA and the finite guard as a handful of kernels.

The per-leaf updates of a training step (AdamW's moments and step, the EMA, the NaN/inf guard's
selects, the norms) are elementwise and memory-bound; over the full U-Net's ~200 leaves they are
several hundred small kernels per step (issue #15: the bf16 step ran 993). On flat buffers the same
arithmetic is a few kernels. A `Layout` groups the leaves by what the update treats alike (dtype,
base learning rate, whether weight decay applies), so each group is ONE buffer with scalar settings:

    layout = flat.layout_of(params, adamw_cfg)     # static: built from shapes at trace time
    buffers = layout.flatten(tree)                 # {group name: [N_g]}, one concatenation per group
    tree = layout.unflatten(buffers)               # slices + reshapes, the leaves as they were
    layout.learning_rates(), layout.decays()       # {group name: base lr}, {group name: bool}

`optim.update(g_flat, opt_flat, p_flat, cfg, s, decay_mask=layout.decays(),
learning_rates=layout.learning_rates())` is then the same elementwise arithmetic as on the tree (the
global norms sum in another order: equal to float rounding). The trainer uses it inside its scanned
iteration (`TrainConfig.flat_update`), converting the state once per iteration, so checkpoints and
everything outside keep the tree.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

PyTree = Any


@dataclasses.dataclass(frozen=True)
class Group:
    """One flat buffer: name, dtype, size (elements), base learning rate, weight decay on or off."""

    name: str
    dtype: Any
    size: int
    lr: float
    decays: bool


@dataclasses.dataclass(frozen=True)
class Slot:
    """Where one leaf lives: its group's index, its offset in that buffer, its shape."""

    group: int
    offset: int
    shape: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class Layout:
    """Leaves (in `jax.tree.leaves` order) laid out in `groups` buffers; see the module docstring."""

    treedef: Any
    slots: tuple[Slot, ...]
    groups: tuple[Group, ...]

    def flatten(self, tree: PyTree) -> dict[str, jax.Array]:
        """The tree's leaves concatenated per group: {group name: `[size]`} (dtypes as the layout's)."""
        leaves = self.treedef.flatten_up_to(tree)
        parts: list[list[jax.Array]] = [[] for _ in self.groups]
        for slot, leaf in zip(self.slots, leaves):
            if tuple(jnp.shape(leaf)) != slot.shape:
                raise ValueError(f"a leaf of shape {list(jnp.shape(leaf))} where the layout has {list(slot.shape)}")
            parts[slot.group].append(jnp.ravel(leaf).astype(self.groups[slot.group].dtype))
        return {g.name: (p[0] if len(p) == 1 else jnp.concatenate(p)) for g, p in zip(self.groups, parts)}

    def unflatten(self, buffers: Mapping[str, jax.Array]) -> PyTree:
        """The tree back from its group buffers (static slices, then reshapes)."""
        missing = [g.name for g in self.groups if g.name not in buffers]
        if missing or len(buffers) != len(self.groups):
            raise ValueError(f"flat buffers {sorted(buffers)} do not match the layout's groups "
                             f"{[g.name for g in self.groups]}")
        leaves = []
        for slot in self.slots:
            buf = buffers[self.groups[slot.group].name]
            n = math.prod(slot.shape)
            leaves.append(jax.lax.slice_in_dim(buf, slot.offset, slot.offset + n).reshape(slot.shape))
        return self.treedef.unflatten(leaves)

    def learning_rates(self) -> dict[str, float]:
        return {g.name: g.lr for g in self.groups}

    def decays(self) -> dict[str, bool]:
        return {g.name: g.decays for g in self.groups}


def layout_of(params: PyTree, adamw_cfg=None, decay_mask: PyTree | None = None) -> Layout:
    """The layout of `params` (arrays or ShapeDtypeStructs; shapes and dtypes are all it reads), grouped
    by (dtype, the leaf's lr under `adamw_cfg`'s lr_groups, weight decay under its no_decay or the
    explicit `decay_mask` tree). Without adamw_cfg: one group per dtype, lr 0, decay on."""
    from secd_jax import optim

    leaves, treedef = jax.tree.flatten(params)
    if not leaves:
        raise ValueError("an empty parameter tree has no flat layout")
    if adamw_cfg is not None:
        lrs = jax.tree.leaves(optim.leaf_learning_rates(params, adamw_cfg))
        decays = optim._resolve_decay_mask(params, adamw_cfg, decay_mask)
    else:
        lrs = [0.0] * len(leaves)
        decays = [True] * len(leaves) if decay_mask is None else jax.tree.leaves(decay_mask)
    keys: dict[tuple, int] = {}
    sizes: list[int] = []
    slots = []
    for leaf, lr, dec in zip(leaves, lrs, decays):
        dtype = np.dtype(leaf.dtype)
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"flat layout: a parameter of dtype {dtype} (only floating parameters are trained)")
        k = (dtype.name, float(lr), bool(dec))
        if k not in keys:
            keys[k] = len(keys)
            sizes.append(0)
        g = keys[k]
        shape = tuple(int(d) for d in leaf.shape)
        slots.append(Slot(g, sizes[g], shape))
        sizes[g] += math.prod(shape)
    groups = tuple(Group(f"g{i}_{k[0]}_lr{k[1]:g}_{'decay' if k[2] else 'nodecay'}", np.dtype(k[0]), sizes[i], k[1], k[2])
                   for k, i in keys.items())
    return Layout(treedef, tuple(slots), groups)
