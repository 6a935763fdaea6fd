"""One trainer for every policy: a jitted step (loss -> grads -> AdamW -> EMA), scanned many times per
host iteration, with a thin host loop for logging, evaluation and checkpoints.

    step:       (TrainState, batch) -> (TrainState, metrics)
    iteration:  lax.scan of `steps_per_iter` steps; each draws its batch on the device from `data`
    seeds:      `jax.vmap(iteration, in_axes=(0, None))` trains N seeds in one compiled program
    sweeps:     `jax.vmap(iteration, in_axes=(0, None, 0))` with per-member traced hyperparameters
                (`secd_jax.sweep`): values x seeds in one compiled program

`train_state = init_state(policy, cfg, key)` is a pure function of its key, so a run is a pure function
of (config, key, data). The update is skipped (and counted) when the loss or any gradient is not finite.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp

from secd_jax import _validate as V
from secd_jax import ema as ema_lib
from secd_jax import optim
from secd_jax.policies.base import Policy

SCHEDULES = ("cosine", "constant")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (defaults: the SECD paper's training settings / DP's state-based runs).

    steps: total optimiser steps N (the cosine schedule decays to 0 at N).
    batch_size: observations per step (each gets K candidates inside the SECD loss).
    steps_per_iter: steps fused into one compiled `lax.scan` between host interactions.
    lr, betas, weight_decay, clip_norm: AdamW (PyTorch semantics); encoder_lr: lr of the 'encoder'
      subtree (None = lr; the paper's image runs use 1e-5); lr_groups: more {path prefix: lr} groups
      (e.g. OneDP's {'generator': 1e-6} next to lr 2e-5 for its score network), stored as sorted pairs.
    warmup: linear warm-up steps W; schedule: 'cosine' (with warm-up) or 'constant'.
    ema_power, ema_max_decay: DP's EMA; the EMA parameters are evaluated and checkpointed.
    max_offset: temporal-offset augmentation (0 = off; the paper's robot runs use 4).
    seeds: independent seeds trained together (vmap) in one program.
    devices: data parallelism (`secd_jax.parallel`): each batch is split over this many devices (an
      int, or 'auto' = every device, of every process when run.coordinator joins several); 1 = one
      device, the path every run took before it.
      batch_size must be a multiple of it. The result equals the 1-device run to float rounding.
    sweep: hyperparameter axes traced in the same program (`secd_jax.sweep`): {'policy.<field>' |
      'train.lr_scale': [values]}, stored as ((name, (values...)), ...); () = no sweep. The trained axis
      then holds `members` = (value combinations) x seeds, value-major (member m: combination m // seeds,
      seed m % seeds).
    flat_update: inside the scanned iteration keep parameters, AdamW moments and EMA as a few flat
      buffers (`secd_jax.flat`), so the update is a handful of kernels instead of several per leaf; the
      state is converted once per iteration (checkpoints keep the tree). The same arithmetic: equal to
      the tree update to float rounding (tests/test_flat.py).
    """

    steps: int = 100_000
    batch_size: int = 100
    steps_per_iter: int = 100
    lr: float = 1e-4
    encoder_lr: float | None = None
    lr_groups: Any = ()
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    clip_norm: float | None = None
    warmup: int = 500
    schedule: str = "cosine"
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    max_offset: int = 0
    seeds: int = 1
    devices: int | str = 1
    sweep: Any = ()
    flat_update: bool = False

    def __post_init__(self):
        V.check_int("TrainConfig.steps", self.steps, min_value=1)
        V.check_int("TrainConfig.batch_size", self.batch_size, min_value=1)
        V.check_int("TrainConfig.steps_per_iter", self.steps_per_iter, min_value=1)
        V.check_int("TrainConfig.warmup", self.warmup, min_value=0)
        V.check_int("TrainConfig.max_offset", self.max_offset, min_value=0)
        V.check_int("TrainConfig.seeds", self.seeds, min_value=1)
        if not isinstance(self.flat_update, bool):
            raise ValueError(f"TrainConfig.flat_update must be true or false; got {self.flat_update!r}")
        if self.devices != "auto":
            V.check_int("TrainConfig.devices", self.devices, min_value=1)
            if self.batch_size % self.devices:
                raise ValueError(f"TrainConfig.batch_size={self.batch_size} must be a multiple of "
                                 f"TrainConfig.devices={self.devices}: every device computes the same share")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"TrainConfig.schedule must be one of {SCHEDULES}; got {self.schedule!r}")
        object.__setattr__(self, "betas", tuple(self.betas))
        groups = self.lr_groups.items() if isinstance(self.lr_groups, Mapping) else self.lr_groups
        object.__setattr__(self, "lr_groups", tuple(sorted((str(k), float(v)) for k, v in groups)))
        if self.sweep:
            from secd_jax import sweep as sweep_lib  # names and value lists; the policy checks the rest

            try:
                axes = sweep_lib.Sweep.parse(self.sweep).axes
            except (TypeError, ValueError) as exc:
                raise ValueError(f"TrainConfig.sweep: {exc}") from None
            object.__setattr__(self, "sweep", axes)
        else:
            object.__setattr__(self, "sweep", ())
        # Build once so bad optimiser / EMA values fail here, naming TrainConfig's fields.
        self.adamw()
        self.ema()

    @property
    def members(self) -> int:
        """Models trained side by side: seeds x the sweep's value combinations (seeds without a sweep)."""
        n = 1
        for _, values in self.sweep:
            n *= len(values)
        return self.seeds * n

    def adamw(self) -> optim.AdamWConfig:
        groups = dict(self.lr_groups)
        if self.encoder_lr is not None:
            groups["encoder"] = self.encoder_lr
        return optim.AdamWConfig(
            lr=self.lr, betas=self.betas, weight_decay=self.weight_decay, clip_norm=self.clip_norm, lr_groups=groups
        )

    def ema(self) -> ema_lib.EmaConfig:
        return ema_lib.EmaConfig(power=self.ema_power, max_decay=self.ema_max_decay)

    def lr_scale(self, count: jax.Array) -> jax.Array:
        if self.schedule == "constant":
            return optim.constant(count)
        return optim.cosine_with_warmup(count, self.warmup, self.steps)


class TrainState(NamedTuple):
    """Everything a run needs to continue exactly: parameters, optimiser, EMA, RNG, counters."""

    params: Any
    opt: optim.OptState
    ema: ema_lib.EmaState
    key: jax.Array
    step: jax.Array  # int32 [] optimiser steps attempted
    skipped: jax.Array  # int32 [] updates skipped by the NaN/inf guard


def init_state(policy: Policy, cfg: TrainConfig, key: jax.Array) -> TrainState:
    """A fresh state from one key (parameters from `fold_in(key, 0)`, the step stream from 1)."""
    params = policy.init(jax.random.fold_in(key, 0))
    return TrainState(
        params=params,
        opt=optim.init(params),
        ema=ema_lib.init(params),
        key=jax.random.fold_in(key, 1),
        step=jnp.zeros((), jnp.int32),
        skipped=jnp.zeros((), jnp.int32),
    )


def _all_finite(tree) -> jax.Array:
    """True iff every entry of every leaf is finite, as ONE reduction.

    `all(stack(per-leaf all))` becomes a chain of ~100 scalar ANDs that XLA copies into each of the
    ~300 `where(finite, new, old)` fusions of the guarded update (an HLO 10x larger, CPU compile time
    doubled). One reduction over the concatenated leaves is a single fusion that is not copied.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.isfinite(jnp.concatenate([jnp.ravel(x) for x in leaves])))


LR_SCALE = "lr_scale"  # the trainer's own traced hyperparameter: a factor on every group's learning rate


def make_step(policy: Policy, cfg: TrainConfig, *, axis_name: str | None = None, layout=None) -> Callable:
    """(state, batch[, hparams]) -> (state, metrics): one guarded AdamW + EMA update.

    With `axis_name` (inside shard_map over a 'data' axis) gradients and metrics are averaged over the
    axis, so every replica applies the same update. hparams: a sweep member's traced values
    (`secd_jax.sweep`): 'lr_scale' multiplies the learning-rate schedule, the other keys (the policy's
    `Policy.hparams` fields) go to its loss; None or {} is the unswept program. layout: a
    `secd_jax.flat.Layout`; the state's params, moments and EMA are then its flat group buffers
    (`flat_state`): the loss sees the tree, the gradient is flattened once, the update runs per group.
    """
    adamw, ema_cfg = cfg.adamw(), cfg.ema()
    update_kw = {}
    if layout is not None:  # the groups carry each leaf's lr and decay: one scalar setting per buffer
        update_kw = {"decay_mask": layout.decays(), "learning_rates": layout.learning_rates()}
        adamw = dataclasses.replace(adamw, lr_groups=(), no_decay=())

    def loss_with(params, batch, key, loss_hp):
        return policy.loss_fn(params, batch, key, loss_hp) if loss_hp else policy.loss_fn(params, batch, key)

    loss_and_grad = jax.value_and_grad(loss_with, has_aux=True)

    def step(state: TrainState, batch: Mapping[str, Any], hparams: Mapping[str, Any] | None = None):
        hp = dict(hparams or {})
        lr_factor = hp.pop(LR_SCALE, None)
        unknown = sorted(set(hp) - set(policy.hparams))
        if unknown:
            raise ValueError(f"{policy.name} traces only {list(policy.hparams) + [LR_SCALE]}; got {unknown}")
        key, loss_key = jax.random.split(state.key)
        params = state.params if layout is None else layout.unflatten(state.params)
        (loss, metrics), grads = loss_and_grad(params, batch, loss_key, hp)
        if layout is not None:
            grads = layout.flatten(grads)
        if axis_name is not None:
            grads = jax.lax.pmean(grads, axis_name)
            loss, metrics = jax.lax.pmean((loss, metrics), axis_name)
        finite = jnp.isfinite(loss) & _all_finite(grads)
        scale = cfg.lr_scale(state.opt.count)
        if lr_factor is not None:
            scale = scale * lr_factor
        new_params, new_opt, info = optim.update(grads, state.opt, state.params, adamw, scale, **update_kw)
        new_ema = ema_lib.update(state.ema, new_params, ema_cfg)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
        state = TrainState(
            params=keep(new_params, state.params),
            opt=keep(new_opt, state.opt),
            ema=keep(new_ema, state.ema),
            key=key,
            step=state.step + 1,
            skipped=state.skipped + (~finite).astype(jnp.int32),
        )
        metrics = dict(metrics, loss=loss, grad_norm=info["grad_norm"], lr=info["lr"], finite=finite.astype(jnp.float32))
        return state, metrics

    return step


def make_iteration(policy: Policy, cfg: TrainConfig, sampler: Callable[[Any, jax.Array], Mapping[str, Any]]):
    """(state, data[, hparams]) -> (state, metrics `[steps_per_iter]`): `steps_per_iter` steps in one
    `lax.scan`.

    sampler(data, key) -> batch draws a batch on the device (e.g. `secd_jax.data.sample_batch`); `data`
    is an argument (not a closure constant) so large datasets are not baked into the program. hparams:
    as `make_step`, the same for every step of the iteration. With `cfg.flat_update` the scan carries
    the state's flat form (`flat_state`); it comes back as the tree.
    """
    def iteration(state: TrainState, data: Any, hparams: Mapping[str, Any] | None = None):
        layout = None
        if cfg.flat_update:  # built from the (per-member) shapes being traced
            from secd_jax import flat

            layout = flat.layout_of(state.params, cfg.adamw())
            state = flat_state(layout, state)
        step = make_step(policy, cfg, layout=layout)

        def body(s, _):
            batch_key = jax.random.fold_in(s.key, 0x5EED)
            return step(s, sampler(data, batch_key), hparams)

        state, metrics = jax.lax.scan(body, state, None, length=cfg.steps_per_iter)
        return (state if layout is None else tree_state(layout, state)), metrics

    return iteration


def _map_params(convert: Callable, state: TrainState) -> TrainState:
    """`convert` applied to the four parameter-shaped parts: params, AdamW moments, EMA params."""
    return state._replace(params=convert(state.params),
                          opt=state.opt._replace(mu=convert(state.opt.mu), nu=convert(state.opt.nu)),
                          ema=state.ema._replace(params=convert(state.ema.params)))


def flat_state(layout, state: TrainState) -> TrainState:
    """The state with params, AdamW moments and EMA params as `layout`'s flat group buffers."""
    return _map_params(layout.flatten, state)


def tree_state(layout, state: TrainState) -> TrainState:
    """`flat_state` undone: every buffer back to the parameter tree."""
    return _map_params(layout.unflatten, state)


def summarize(metrics: Mapping[str, jax.Array], *, seed_axis: bool = False) -> dict[str, jax.Array]:
    """Mean over the scanned step axis: axis 0 of `[T, ...]`, or axis 1 of per-seed `[S, T, ...]`."""
    axis = 1 if seed_axis else 0
    return {k: jnp.mean(v.astype(jnp.float32), axis=axis) for k, v in metrics.items()}


# ------------------------------------------------------------------------------------------ host loop
def init_states(policy: Policy, cfg: TrainConfig, root_key: jax.Array, seed_index=None) -> TrainState:
    """`cfg.members` states (`cfg.seeds` without a sweep) stacked on a leading axis; seed s uses
    fold_in(root_key, s). A sweep's members repeat the seeds 0..S-1 per value combination, so member
    (values v, seed s) starts exactly as seed s of an unswept run. seed_index: `[M]` the seed of each
    slot instead."""
    seeds = jnp.arange(cfg.members) % cfg.seeds if seed_index is None else jnp.asarray(seed_index, jnp.int32)
    keys = jax.vmap(lambda s: jax.random.fold_in(root_key, s))(seeds)
    return jax.jit(jax.vmap(lambda k: init_state(policy, cfg, k)))(keys)


def make_seeded_iteration(policy: Policy, cfg: TrainConfig, sampler: Callable, mesh=None, *,
                          swept: bool = False) -> Callable:
    """jit(vmap(iteration)) over the seed axis; the data is shared; the input state buffer is donated.
    With a device mesh (`parallel.make_mesh`) every sampled batch is split over its 'data' axis; the
    state and data passed in should then be replicated on it (`parallel.replicate`). swept: the program
    takes a third argument, the members' hyperparameters {name: `[M]` (or `[M, R]`)}, mapped with the
    state's leading axis (`secd_jax.sweep.member_hparams`)."""
    if mesh is not None:
        from secd_jax import parallel

        parallel.check_batch(mesh, cfg.batch_size)
        sampler = parallel.sharded_sampler(sampler, mesh)
    in_axes = (0, None, 0) if swept else (0, None)
    return jax.jit(jax.vmap(make_iteration(policy, cfg, sampler), in_axes=in_axes), donate_argnums=(0,))


def device_memory_bytes(device=None) -> int | None:
    """What one device can hold: the accelerator's allocator limit, or the host's physical memory on CPU."""
    device = device or jax.local_devices()[0]  # with several processes jax.devices()[0] may be another's
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(compiled, cfg: TrainConfig, available: int | None = None) -> int | None:
    """Refuse a compiled iteration whose buffers (arguments + outputs - donated + temporaries, XLA's own
    estimate) exceed the device's memory, naming the settings that size it; returns the bytes needed.
    Without it a huge `train.batch_size` compiles and then dies in an allocator error after minutes."""
    stats = compiled.memory_analysis()
    if stats is None:  # a backend without the analysis: nothing to check
        return None
    needed = (stats.argument_size_in_bytes + stats.output_size_in_bytes - stats.alias_size_in_bytes
              + stats.temp_size_in_bytes)
    available = device_memory_bytes() if available is None else available
    if available is not None and needed > available:
        raise MemoryError(
            f"one training iteration needs about {needed / 2**30:.1f} GiB but the device holds "
            f"{available / 2**30:.1f} GiB: lower train.batch_size (now {cfg.batch_size}), train.seeds "
            f"(now {cfg.seeds}), the values of train.sweep (now {cfg.members} models side by side) or the network's size")
    return needed


def fit(
    policy: Policy,
    cfg: TrainConfig,
    data: Any,
    sampler: Callable,
    state: TrainState,
    *,
    callback: Callable[[int, TrainState, dict], None] | None = None,
    progress: bool = True,
    until: int | None = None,
) -> TrainState:
    """Run iterations until `cfg.steps` optimiser steps (continuing from `state.step`).

    `state` carries a leading seed axis (see `init_states`). After every iteration `callback(iteration,
    state, metrics)` is called on the host with the per-seed mean metrics of that iteration (one
    device-to-host transfer per iteration); it does the logging, evaluation and checkpointing.
    `until` stops after that many optimiser steps in total (the schedule still spans `cfg.steps`).
    With `cfg.devices` other than 1 the state and data are replicated over a mesh of that many local
    devices and each batch is split over them (`secd_jax.parallel`); the returned state is replicated.
    """
    from tqdm import tqdm

    mesh = None
    if cfg.devices != 1:
        from secd_jax import parallel

        mesh = parallel.make_mesh(cfg.devices)
        state, data = parallel.replicate(state, mesh), parallel.replicate(data, mesh)
    args = ()
    if cfg.sweep:  # the members' traced values, one more argument of the same program
        from secd_jax import sweep as sweep_lib

        hp, _ = sweep_lib.member_hparams(sweep_lib.Sweep(cfg.sweep), policy, cfg.seeds)
        args = (hp,) if mesh is None else (parallel.replicate(hp, mesh),)
    iteration = make_seeded_iteration(policy, cfg, sampler, mesh, swept=bool(cfg.sweep))
    done = int(jax.device_get(state.step)[0])
    total_iters = -(-(cfg.steps if until is None else min(until, cfg.steps)) // cfg.steps_per_iter)
    first = done // cfg.steps_per_iter
    if first < total_iters:  # compiled ahead (jit reuses it) so an impossible size fails before it runs
        check_memory(iteration.lower(state, data, *args).compile(), cfg)
        if mesh is not None:
            parallel.barrier()  # several processes: all compiled before the first collective
    bar = tqdm(total=total_iters, initial=first, desc=f"train {policy.name}", unit="it", disable=not progress)
    for it in range(first, total_iters):
        state, metrics = iteration(state, data, *args)
        host = jax.device_get(summarize(metrics, seed_axis=True))
        bar.update(1)
        bar.set_postfix(loss=f"{float(host['loss'].mean()):.4f}", skipped=int(jax.device_get(state.skipped).sum()))
        if callback is not None:
            callback(it + 1, state, host)
    bar.close()
    return state
