"""AdamW with PyTorch's exact semantics, learning-rate schedules and global-norm clipping, over pytrees.

The update of one leaf at step k = 1, 2, ... (what `torch.optim.AdamW` does; Diffusion Policy trains with it):

    p <- p (1 - lr wd)                                   # decoupled decay, applied FIRST
    m <- b1 m + (1 - b1) g
    v <- b2 v + (1 - b2) g^2
    p <- p - (lr / (1 - b1^k)) m / (sqrt(v) / sqrt(1 - b2^k) + eps)

eps is added AFTER sqrt(v) is bias-corrected (not the "eps inside" variant of some JAX libraries), and
decay uses the scheduled lr. `lr` is per leaf: `cfg.lr`, or the lr of the longest `cfg.lr_groups`
path prefix that matches the leaf (the paper trains the image encoder at 1e-5, the generator at 1e-4),
times the traced schedule factor `lr_scale`.

Everything here is a pure function: `init(params) -> OptState`, `update(grads, state, params, cfg,
lr_scale) -> (params, state, info)`. The state is a NamedTuple of plain arrays whose `mu`/`nu` mirror
the params dict, so checkpoints key it by the same readable paths (`state._asdict()` gives a dict).
"""

from __future__ import annotations

import dataclasses
import fnmatch
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp

from secd_jax import _tree
from secd_jax._fusion import computed_once
from secd_jax._validate import check_float, check_int, is_traced

PyTree = Any

# torch.nn.utils.clip_grad_norm_ divides by (norm + 1e-6); keep it so clipped runs match torch bit-for-bit.
_CLIP_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class AdamWConfig:
    """AdamW hyper-parameters (defaults: the paper's / Diffusion Policy's state-based runs).

    lr: base learning rate, > 0.
    betas: (b1, b2), each in [0, 1).
    eps: added to the bias-corrected sqrt(v), > 0.
    weight_decay: decoupled decay coefficient, >= 0 (DP decays every parameter).
    clip_norm: None (no clipping, DP's default) or a max global gradient norm > 0, applied like
        `torch.nn.utils.clip_grad_norm_` before the moments are updated.
    lr_groups: {path prefix: lr}. A prefix is a "/"-joined key path ("encoder", "encoder/conv0");
        a leaf takes the lr of the longest prefix matching whole leading keys of its path, `lr`
        elsewhere. Given as a mapping, stored as a sorted tuple of pairs so the config stays hashable
        (usable as a static jit argument).
    no_decay: glob patterns of leaves that get no weight decay. A pattern without "/" is matched
        against every key of a leaf's path (("bias", "scale") or ("*norm*",)); a pattern with "/"
        against the full "/"-joined path. Empty = decay everything.
    """

    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    weight_decay: float = 1e-6
    clip_norm: float | None = None
    lr_groups: tuple[tuple[str, float], ...] | Mapping[str, float] = ()
    no_decay: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "lr", check_float("AdamWConfig.lr", self.lr, low=0.0, low_inclusive=False))
        if not isinstance(self.betas, (tuple, list)) or len(self.betas) != 2:
            raise ValueError(f"AdamWConfig.betas must be a pair (b1, b2) in [0, 1); got {self.betas!r}")
        betas = tuple(
            check_float(f"AdamWConfig.betas[{i}]", b, low=0.0, high=1.0, high_inclusive=False)
            for i, b in enumerate(self.betas)
        )
        object.__setattr__(self, "betas", betas)
        object.__setattr__(self, "eps", check_float("AdamWConfig.eps", self.eps, low=0.0, low_inclusive=False))
        object.__setattr__(
            self, "weight_decay", check_float("AdamWConfig.weight_decay", self.weight_decay, low=0.0)
        )
        if self.clip_norm is not None:
            object.__setattr__(
                self,
                "clip_norm",
                check_float("AdamWConfig.clip_norm", self.clip_norm, low=0.0, low_inclusive=False),
            )
        groups = self.lr_groups.items() if isinstance(self.lr_groups, Mapping) else self.lr_groups
        clean = []
        for item in groups:
            if not isinstance(item, (tuple, list)) or len(item) != 2:
                raise ValueError(f"AdamWConfig.lr_groups entries must be (path prefix, lr) pairs; got {item!r}")
            prefix, lr = item
            if not isinstance(prefix, str) or not _split(prefix):
                raise ValueError(f"AdamWConfig.lr_groups keys must be non-empty '/'-joined paths; got {prefix!r}")
            clean.append(("/".join(_split(prefix)), check_float(f"AdamWConfig.lr_groups[{prefix!r}]", lr, low=0.0, low_inclusive=False)))
        if len({p for p, _ in clean}) != len(clean):
            raise ValueError(f"AdamWConfig.lr_groups has a repeated path prefix: {[p for p, _ in clean]}")
        object.__setattr__(self, "lr_groups", tuple(sorted(clean)))
        if isinstance(self.no_decay, str):
            raise ValueError(f"AdamWConfig.no_decay must be a tuple of patterns, not a string; got {self.no_decay!r}")
        no_decay = tuple(self.no_decay)
        if any(not isinstance(p, str) or not p for p in no_decay):
            raise ValueError(f"AdamWConfig.no_decay must hold non-empty glob strings; got {no_decay!r}")
        object.__setattr__(self, "no_decay", no_decay)


class OptState(NamedTuple):
    """count: int32 [] number of updates done; mu, nu: first/second moments, same tree as params."""

    count: jax.Array
    mu: PyTree
    nu: PyTree


# ----------------------------------------------------------------------------------------- paths


def _split(path: str) -> tuple[str, ...]:
    return tuple(k for k in path.split("/") if k)


def leaf_paths(tree: PyTree) -> list[tuple[str, ...]]:
    """Key path of every leaf (in `jax.tree.leaves` order) as a tuple of strings."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [_tree.key_names(path) for path, _ in flat]


def _check_same_tree(name: str, tree: PyTree, ref_name: str, ref: PyTree) -> None:
    got, want = jax.tree.structure(tree), jax.tree.structure(ref)
    if got != want:
        raise ValueError(
            f"{name} must have the same tree structure as {ref_name}; got {got.num_leaves} leaves "
            f"{sorted('/'.join(p) for p in leaf_paths(tree))[:8]}... vs {want.num_leaves} leaves "
            f"{sorted('/'.join(p) for p in leaf_paths(ref))[:8]}... (full: {got} vs {want})"
        )


def leaf_learning_rates(params: PyTree, cfg: AdamWConfig) -> PyTree:
    """The base lr (before the schedule factor) of every leaf, as a tree of Python floats.

    Raises ValueError if an `lr_groups` prefix matches no leaf (a typo would otherwise silently train
    that subtree at the default lr).
    """
    paths = leaf_paths(params)
    used = set()
    lrs = []
    for path in paths:
        best, lr = -1, cfg.lr
        for prefix, group_lr in cfg.lr_groups:
            keys = _split(prefix)
            if path[: len(keys)] == keys and len(keys) > best:
                best, lr, chosen = len(keys), group_lr, prefix
        if best >= 0:
            used.add(chosen)
        lrs.append(lr)
    unused = [p for p, _ in cfg.lr_groups if p not in used]
    if unused:
        raise ValueError(
            f"AdamWConfig.lr_groups prefixes {unused} match no parameter; top-level keys are "
            f"{sorted({p[0] for p in paths if p})}"
        )
    return jax.tree.unflatten(jax.tree.structure(params), lrs)


def decay_mask_from_patterns(params: PyTree, patterns: tuple[str, ...]) -> PyTree:
    """Tree of bools, True where weight decay applies (no pattern of `patterns` matches the leaf)."""

    def decays(path: tuple[str, ...]) -> bool:
        full = "/".join(path)
        for pat in patterns:
            if "/" in pat:
                if fnmatch.fnmatchcase(full, pat):
                    return False
            elif any(fnmatch.fnmatchcase(k, pat) for k in path):
                return False
        return True

    return jax.tree.unflatten(jax.tree.structure(params), [decays(p) for p in leaf_paths(params)])


def _resolve_decay_mask(params: PyTree, cfg: AdamWConfig, decay_mask: Any) -> list[Any]:
    if decay_mask is None:
        return jax.tree.leaves(decay_mask_from_patterns(params, cfg.no_decay))
    if cfg.no_decay:
        raise ValueError(
            "decay_mask and AdamWConfig.no_decay were both given; use one (no_decay for serialisable "
            "configs, decay_mask for an explicit tree or predicate)"
        )
    if callable(decay_mask):
        return [bool(decay_mask("/".join(p))) for p in leaf_paths(params)]
    _check_same_tree("decay_mask", decay_mask, "params", params)
    return jax.tree.leaves(decay_mask)


# ------------------------------------------------------------------------------------ clipping


def global_norm(tree: PyTree) -> jax.Array:
    """sqrt of the sum of squares of every element of every leaf; [] scalar."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.result_type(float))
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in leaves))


def clip_by_global_norm(tree: PyTree, max_norm: float) -> tuple[PyTree, jax.Array]:
    """Scale `tree` by min(1, max_norm / (norm + 1e-6)) like torch's clip_grad_norm_; returns (tree, norm)."""
    max_norm = check_float("max_norm", max_norm, low=0.0, low_inclusive=False)
    norm = global_norm(tree)
    coef = jnp.minimum(max_norm / (norm + _CLIP_EPS), 1.0)
    return jax.tree.map(lambda x: x * coef.astype(x.dtype), tree), norm


# ------------------------------------------------------------------------------------ schedules


def constant(step: jax.Array | int) -> jax.Array:
    """lr factor 1 at every step (jittable; `step` may be traced)."""
    return jnp.ones(jnp.shape(step), jnp.result_type(float))


def cosine_with_warmup(step: jax.Array | int, warmup: int, total: int) -> jax.Array:
    """lr factor of update `step` (0-based, may be traced): s/W for s < W, else 0.5 (1 + cos(pi (s-W)/(N-W))).

    Matches diffusers' get_cosine_schedule_with_warmup(num_cycles=0.5) under torch's LambdaLR, including
    its max(1, .) guards for W = 0 or N <= W, so update 0 has factor 0 when W > 0. One deliberate
    difference: past `total` the factor stays 0 (diffusers' cosine would rise again).
    warmup W >= 0 and total N >= 1 are static Python ints.
    """
    warmup = check_int("warmup", warmup, min_value=0)
    total = check_int("total", total, min_value=1)
    s = jnp.asarray(step).astype(jnp.result_type(float))
    warm = s / max(1, warmup)
    progress = jnp.clip((s - warmup) / max(1, total - warmup), 0.0, 1.0)
    return jnp.where(s < warmup, warm, 0.5 * (1.0 + jnp.cos(jnp.pi * progress)))


# ---------------------------------------------------------------------------------------- AdamW


def init(params: PyTree) -> OptState:
    """Zero moments shaped like `params` and count 0."""
    zeros = jax.tree.map(jnp.zeros_like, params)
    return OptState(count=jnp.zeros((), jnp.int32), mu=zeros, nu=jax.tree.map(jnp.zeros_like, params))


def update(
    grads: PyTree,
    state: OptState,
    params: PyTree,
    cfg: AdamWConfig,
    lr_scale: jax.Array | float = 1.0,
    *,
    decay_mask: PyTree | Callable[[str], bool] | None = None,
    learning_rates: PyTree | None = None,
) -> tuple[PyTree, OptState, dict[str, jax.Array]]:
    """One AdamW step. Returns (new_params, new_state, info).

    grads, params: the same tree. lr_scale: schedule factor for this update ([] scalar, may be traced),
    e.g. `cosine_with_warmup(state.count, W, N)`. decay_mask: optional tree of bools (True = decay) or a
    predicate on the "/"-joined leaf path, instead of `cfg.no_decay`. learning_rates: optional tree of
    each leaf's base lr (Python floats), instead of `cfg.lr` / `cfg.lr_groups` (which must then be
    empty); `secd_jax.flat` passes its groups' rates so.
    info: grad_norm (global norm before clipping), update_norm (global norm of new_params - params),
    lr (base lr times lr_scale; the default group's lr).
    """
    if not isinstance(cfg, AdamWConfig):
        raise ValueError(f"cfg must be an AdamWConfig; got {type(cfg).__name__}")
    if not isinstance(state, OptState):
        raise ValueError(f"state must be an OptState (from optim.init); got {type(state).__name__}")
    _check_same_tree("grads", grads, "params", params)
    _check_same_tree("state.mu", state.mu, "params", params)
    _check_same_tree("state.nu", state.nu, "params", params)
    if not is_traced(lr_scale):
        check_float("lr_scale", lr_scale, low=0.0)

    treedef = jax.tree.structure(params)
    p_leaves = treedef.flatten_up_to(params)
    g_leaves = treedef.flatten_up_to(grads)
    m_leaves = treedef.flatten_up_to(state.mu)
    v_leaves = treedef.flatten_up_to(state.nu)
    if learning_rates is None:
        lr_leaves = treedef.flatten_up_to(leaf_learning_rates(params, cfg))
    else:
        if cfg.lr_groups:
            raise ValueError("learning_rates and AdamWConfig.lr_groups were both given; use one")
        _check_same_tree("learning_rates", learning_rates, "params", params)
        lr_leaves = [check_float("learning_rates leaf", lr, low=0.0) for lr in treedef.flatten_up_to(learning_rates)]
    decay_leaves = _resolve_decay_mask(params, cfg, decay_mask)

    grad_norm = global_norm(g_leaves)
    b1, b2 = cfg.betas
    count = state.count + 1
    k = count.astype(jnp.result_type(float))
    lr_scale = jnp.asarray(lr_scale, jnp.result_type(float))
    coef = jnp.minimum(cfg.clip_norm / (grad_norm + _CLIP_EPS), 1.0) if cfg.clip_norm is not None else jnp.ones_like(k)
    # every per-leaf update below reads these scalars: computed once, not inside each leaf's fusion
    bias1, bias2_sqrt, lr_scale, coef = computed_once(1.0 - b1**k, jnp.sqrt(1.0 - b2**k), lr_scale, coef)
    if cfg.clip_norm is not None:
        g_leaves = [g * coef.astype(g.dtype) for g in g_leaves]

    new_p, new_m, new_v, deltas = [], [], [], []
    for p, g, m, v, base_lr, decays in zip(p_leaves, g_leaves, m_leaves, v_leaves, lr_leaves, decay_leaves):
        dt = p.dtype
        lr = (base_lr * lr_scale).astype(dt)
        wd = (cfg.weight_decay * jnp.asarray(decays)).astype(dt)
        q = p * (1 - lr * wd)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * jnp.square(g)
        denom = jnp.sqrt(v) / bias2_sqrt.astype(dt) + cfg.eps
        q = q - (lr / bias1.astype(dt)) * (m / denom)
        new_p.append(q)
        new_m.append(m)
        new_v.append(v)
        deltas.append(q - p)

    info = {
        "grad_norm": grad_norm,
        "update_norm": global_norm(deltas),
        "lr": cfg.lr * lr_scale,
    }
    new_state = OptState(count=count, mu=treedef.unflatten(new_m), nu=treedef.unflatten(new_v))
    return treedef.unflatten(new_p), new_state, info
