"""The main job: demonstrations -> data -> one trainer (N seeds in one program) -> closed-loop evaluation
-> checkpoints, metrics, report, videos and clock plots, all under one run directory.

    run_dir/config.json        the full config (also inside every checkpoint)
    run_dir/metrics.jsonl      one line per logged iteration (per-seed losses) and per evaluation
    run_dir/tensorboard/seed_<s>/  the same scalars as TensorBoard event files (run.tensorboard)
    run_dir/normalizers.json   obs / action normalisers fitted on the training split
    run_dir/data.json          the demonstrations learned from (path, episode counts, generator), at the start
    run_dir/ckpt_*.npz/.json   checkpoints (see secd_jax.checkpoint); best.npz; last.json
    run_dir/results.json       per-seed best / final-five mean, across-seed mean and std, last eval
    run_dir/videos/*.mp4/.png  rollouts of the final EMA policy; run_dir/clock.png the predicted clock
                               (secd_jax.media); a sweep: run_dir/value_<i>/ (videos/, clock.png) per value,
                               of its first seed
The trainer's callback is composed from secd_jax.progress (metrics log, divergence guard, evaluator,
checkpointer).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import (_io, checkpoint, config as config_lib, data as data_lib, evaluate, latency, media, normalizer,
                      parallel, progress, stats, sweep as sweep_lib, train)
from secd_jax.policies import registry
from secd_jax.policies.base import Distilled, backbone_config, backbone_fields


TrainingDiverged = progress.TrainingDiverged  # raised by `run`; defined with the guard that raises it


def log(msg: str) -> None:
    print(f"[secd {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def make_env(cfg: config_lib.ExperimentConfig):
    """The task's env: an MJX env, or for a RoboMimic task (`robomimic/<task>`) the description of the
    robosuite env its dataset was recorded in (`envs.robomimic`; its config must be `resolve_task`ed)."""
    import envs

    if cfg.task.name.startswith(ROBOMIMIC_PREFIX):
        from envs import robomimic

        return robomimic.make_env(cfg.task)
    return envs.make(cfg.task.name, **dict(cfg.task.env))


ROBOMIMIC_PREFIX = "robomimic/"


def resolve_task(cfg: config_lib.ExperimentConfig) -> config_lib.ExperimentConfig:
    """cfg with a RoboMimic task's env description read from its dataset into task.env
    (`envs.robomimic.resolve_task`), so that the saved config rebuilds the env without the dataset;
    other tasks unchanged."""
    if not cfg.task.name.startswith(ROBOMIMIC_PREFIX):
        return cfg
    from envs import robomimic

    return dataclasses.replace(cfg, task=robomimic.resolve_task(cfg.task))


def ensure_demos(cfg: config_lib.ExperimentConfig, env, run_dir: pathlib.Path) -> pathlib.Path:
    """The demo file of the task: the configured path, or expert demos generated once into run_dir."""
    if cfg.task.demos:
        path = pathlib.Path(cfg.task.demos)
        if not path.exists():
            raise ValueError(f"task.demos = {path} does not exist (omit it to generate expert demonstrations)")
        return path
    path = run_dir / "demos.hdf5"
    if path.exists():
        return path
    from envs import demos

    log(f"generating {cfg.task.num_demos} expert demonstrations of {env.name} -> {path}")
    episodes, stats = demos.generate(env, cfg.task.num_demos, batch=min(64, cfg.task.num_demos), seed=cfg.task.demo_seed,
                                     noise=cfg.task.demo_noise, progress=cfg.run.progress,
                                     post_success_steps=cfg.task.demo_post_success, perturb=cfg.task.demo_perturb,
                                     grasp_offset=cfg.task.demo_grasp_offset, grasp_labels=cfg.task.demo_grasp_labels)
    demos.write_demos(str(path), episodes, demos.env_args(env))
    log(f"expert success rate {stats['success_rate']:.2f} over {stats['attempts']} attempts ({stats['seconds']:.0f} s)")
    return path


def obs_indices(env, keys: tuple[str, ...]) -> np.ndarray:
    """Positions of the chosen obs fields inside the env's flat observation, in `keys` order."""
    slices = env.obs_slices()
    unknown = [k for k in keys if k not in slices]
    if unknown:
        raise ValueError(f"task.obs_keys has unknown field(s) {unknown}; {env.name} observes {list(slices)}")
    return np.concatenate([np.arange(slices[k].start, slices[k].stop) for k in keys])


@dataclasses.dataclass(frozen=True)
class Prepared:
    """What a run (or an evaluation of one) is built from.

    env, policy; planner: the evaluator's planner (raw env observations in, raw actions out);
    normalizers: {"obs", "action"} NormParams; obs_keys: the env observation fields the policy sees and
    obs_index [Do] their positions in the env's flat observation; dataset: the normalised device dataset
    (None when prepared for evaluation only); info: data provenance (demos path, episode counts).
    """

    env: Any
    policy: Any
    planner: Any
    normalizers: dict
    obs_keys: tuple
    obs_index: np.ndarray
    dataset: Any = None
    info: dict = dataclasses.field(default_factory=dict)


def load_store(cfg: config_lib.ExperimentConfig, env, path, keys: tuple[str, ...]):
    """The demonstrations as the policy learns them: obs fields `keys`, actions in `task.action_repr`.

    'setpoint' replaces each recorded increment by the set-point it commanded (`envs.gripper.
    setpoint_actions`, from the recorded `tcp_setpoint` before the step), so the action normaliser,
    the dataset and every diagnostic see the same targets the evaluator converts back.
    """
    if cfg.task.action_repr == "delta":
        return data_lib.load_dataset(path, obs_keys=keys)
    from envs import gripper

    sp_key = gripper.SETPOINT_OBS_KEY
    if sp_key not in env.obs_sizes:
        raise ValueError(f"task.action_repr='setpoint' needs an env that observes {sp_key!r}; {env.name} observes {list(env.obs_sizes)}")
    extra = () if sp_key in keys else (sp_key,)
    store = data_lib.load_dataset(path, obs_keys=tuple(keys) + extra)
    c = env.config
    actions = gripper.setpoint_actions(np.asarray(store.obs[sp_key], np.float32), np.asarray(store.actions, np.float32),
                                       c.action_scale, c.workspace_lo, c.workspace_hi)
    return dataclasses.replace(store, obs={k: store.obs[k] for k in keys}, obs_keys=tuple(keys), actions=actions)


def outlier_dims(x: np.ndarray, factor: float = 100.0) -> list[int]:
    """Dimensions of x [N, D] whose full range exceeds `factor` times their 1-99 percentile spread (plus
    the range floor's scale): a few extreme values (a 1e30 glitch in a file) that a min-max normaliser
    would stretch the whole dimension for, squeezing every ordinary value onto one point."""
    x = np.asarray(x, np.float64)
    lo, hi = np.percentile(x, [1, 99], axis=0)
    spread = hi - lo
    full = x.max(0) - x.min(0)
    return [int(i) for i in np.flatnonzero(full > factor * (spread + 1e-3))]


def fit_normalizers(cfg: config_lib.ExperimentConfig, train_store) -> dict:
    """The run's min-max normalisers, fitted on the training split with the task's range floors; warns
    about dimensions stretched by outliers (`outlier_dims`)."""
    for name, x in (("observation", train_store.state_obs()), ("action", train_store.actions)):
        bad = outlier_dims(x)
        if bad:
            log(f"warning: {name} dimension(s) {bad} of the training data hold extreme outliers (range more than "
                f"100x their 1-99 percentile spread, e.g. max |x| {np.abs(np.asarray(x)[:, bad[0]]).max():.3g}); the "
                "min-max normaliser will squeeze their ordinary values together: check the demonstrations")
    return {
        "obs": normalizer.fit(train_store.state_obs(), "limits", min_range=cfg.task.obs_min_range),
        "action": normalizer.fit(train_store.actions, "limits", min_range=cfg.task.action_min_range),
    }


def normalizers_from_checkpoint(arrays, *, where: str) -> dict:
    """The {"obs", "action"} normalisers stored inside a checkpoint's arrays (`checkpoint.load`)."""
    out = {}
    for name in ("obs", "action"):
        prefix = f"normalizers/{name}/"
        entry = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
        if "scale" not in entry or "offset" not in entry:
            raise ValueError(f"{where} holds no {name} normaliser (normalizers/{name}/scale and /offset)")
        params = normalizer.NormParams({k: np.asarray(v) for k, v in entry.items()})
        params["mode"] = "limits"
        out[name] = params
    return out


def _build(cfg, env, normalizers: dict, keys: tuple, teacher=None):
    """(policy, planner, obs_index) for the policy that sees env fields `keys` through `normalizers`."""
    idx = obs_indices(env, tuple(keys))
    obs_dim = int(len(idx))
    for name, dim in (("obs", obs_dim), ("action", env.action_size)):
        have = int(np.shape(normalizers[name]["scale"])[-1])
        if have != dim:
            raise ValueError(f"the run's {name} normaliser is {have}-D but {env.name} with obs_keys {list(keys)} needs {dim}-D")
    obs_spec = {"state": (obs_dim,)}
    kwargs = {} if teacher is None else {"teacher_params": teacher}
    policy = registry.make_policy(cfg.policy_name, cfg.policy, obs_spec, env.action_size, **kwargs)
    base = evaluate.policy_planner(policy, normalizers["obs"], normalizers["action"])
    jidx = jnp.asarray(idx)

    def planner(params, history, state, key):
        return base(params, history[:, jidx], state, key)

    planner.horizon, planner.n_obs_steps = base.horizon, base.n_obs_steps
    planner.method, planner.nfe = base.method, base.nfe  # eval.latency_model prices the policy by these
    if cfg.task.action_repr == "setpoint":  # each executed target -> the env's increment from its set-point
        from envs import gripper

        scale = env.config.action_scale
        planner.to_env_action = lambda state, action: gripper.delta_action(state.info["setpoint"], action, scale)
    return policy, planner, idx


def prepare(cfg: config_lib.ExperimentConfig, run_dir: pathlib.Path, normalizers: dict | None = None) -> Prepared:
    """Env, demonstrations, normalisers, device dataset, policy and the evaluator's planner, for training.

    normalizers: the run's own (a resumed run restores them from its checkpoint); None = fit them on the
    training split of the demonstrations.
    """
    env = make_env(cfg)
    path = ensure_demos(cfg, env, run_dir)
    keys = tuple(cfg.task.obs_keys or env.obs_keys)
    store = load_store(cfg, env, path, keys)
    if store.action_dim != env.action_size:
        raise ValueError(f"{path}: actions are {store.action_dim}-D but {env.name} takes {env.action_size}-D actions")
    train_store, val_store = data_lib.split_store(store)
    if normalizers is None:
        normalizers = fit_normalizers(cfg, train_store)
    teacher = load_teacher(cfg, {"state": (int(train_store.state_obs().shape[1]),)}, store.action_dim)
    policy, planner, idx = _build(cfg, env, normalizers, keys, teacher)
    dataset = data_lib.to_device(train_store, horizon=policy.horizon, n_obs_steps=policy.n_obs_steps)
    dataset = data_lib.normalize_dataset(dataset, normalizers["obs"], normalizers["action"])
    if policy.dataset_neighbors:  # after normalising: neighbours are measured in the trainer's space
        t0 = time.time()
        dataset = data_lib.build_neighbor_index(dataset, policy.dataset_neighbors, log=log)
        log(f"neighbour index: the {policy.dataset_neighbors} nearest windows of other demos for each of "
            f"{dataset.num_windows} windows ({time.time() - t0:.1f} s)")
    info = {
        "demos": str(path),
        "episodes": store.num_episodes,
        "train_episodes": train_store.num_episodes,
        "val_episodes": 0 if val_store is None else val_store.num_episodes,
        "frames": store.num_frames,
        "obs_keys": list(keys),
    }
    generator = (store.metadata.get("env_args") or {}).get("generator")
    if isinstance(generator, dict):  # how the demos were made (expert noise, attempts, ...), from `secd demos`
        info["generator"] = generator
    return Prepared(env, policy, planner, normalizers, keys, idx, dataset, info)


def prepare_eval(cfg: config_lib.ExperimentConfig, normalizers: dict) -> Prepared:
    """Env, policy and planner of a trained run, from its config and its own normalisers: no demos are
    read (a checkpoint evaluates after its demonstrations file has moved), no teacher is loaded
    (distilled students sample without one)."""
    env = make_env(cfg)
    keys = tuple(cfg.task.obs_keys or env.obs_keys)
    policy, planner, idx = _build(cfg, env, normalizers, keys)
    return Prepared(env, policy, planner, normalizers, keys, idx, None, {"obs_keys": list(keys)})


def trained_policy(cfg: config_lib.ExperimentConfig, arrays, *, seed_index: int = 0, where: str = "checkpoint"):
    """(Prepared for evaluation, EMA params of seed `seed_index`) of a checkpoint's arrays
    (`checkpoint.load`), with the run's own normalisers: what `secd eval` and `secd diagnose` evaluate."""
    if not 0 <= seed_index < cfg.train.members:
        raise ValueError(f"seed index must lie in [0, {cfg.train.members - 1}]; got {seed_index}")
    prep, params = trained_policies(cfg, arrays, where=where)
    return prep, jax.tree.map(lambda x: x[seed_index], params)


def trained_policies(cfg: config_lib.ExperimentConfig, arrays, *, where: str = "checkpoint"):
    """(Prepared for evaluation, EMA params of every seed, leading axis [S, ...]) of a checkpoint's
    arrays: what `evaluate.over_seeds` evaluates in one program."""
    prep = prepare_eval(cfg, normalizers_from_checkpoint(arrays, where=where))
    state = restore_state(arrays, prep.policy, cfg.train, where=where)
    return prep, state.ema.params


# Overrides a trained checkpoint may be evaluated under: evaluation settings and env settings (the env's
# dynamics, timing and start distribution), provided the observation and action shapes stay the same.
EVAL_ONLY_PREFIXES = ("eval.", "task.env.")


def eval_config(cfg: config_lib.ExperimentConfig, overrides) -> config_lib.ExperimentConfig:
    """A trained run's config with evaluation-only `overrides` ('eval.*', 'task.env.*', and the policy
    config's INFERENCE_ONLY fields such as 'policy.latent_scale') applied.

    Refuses any other setting (it would change what was trained) and any env setting that changes the
    observation fields the policy reads, their sizes, or the action size: the checkpoint's network and
    normalisers are shaped by those. The check builds both envs and compares their specs.
    """
    overrides = list(overrides)
    # A policy's inference-only fields (its config class's INFERENCE_ONLY, e.g. SECD's latent_scale)
    # change how the trained network is sampled, not what was trained.
    inference = tuple(f"policy.{f}" for f in getattr(type(cfg.policy), "INFERENCE_ONLY", ()))
    keys = [config_lib.parse_override(o)[0] for o in overrides]
    bad = [o for o, k in zip(overrides, keys) if not (k.startswith(EVAL_ONLY_PREFIXES) or k in inference)]
    if bad:
        also = f" and the policy's inference-only {', '.join(inference)}" if inference else ""
        raise ValueError(f"only eval.* and task.env.* settings{also} can change for a trained checkpoint; got {bad}")
    new = config_lib.apply_overrides(cfg, overrides)
    check_eval_fits(new)  # a delay (or a latency) too long for the chunk is refused before any env is built
    if new.task.env == cfg.task.env:
        return new
    trained_env, env = make_env(cfg), make_env(new)
    keys = tuple(cfg.task.obs_keys or trained_env.obs_keys)
    want = {k: trained_env.obs_sizes[k] for k in keys}
    have = {k: env.obs_sizes.get(k) for k in tuple(new.task.obs_keys or env.obs_keys)}
    if have != want or env.action_size != trained_env.action_size:
        changed = [o for o in overrides if o.startswith("task.env.")]
        raise ValueError(f"{changed} change what the policy observes or commands: it was trained on observation "
                         f"{want} and {trained_env.action_size}-D actions, the env would give {have} and "
                         f"{env.action_size}-D actions")
    return new


def evaluate_seeds(prep: Prepared, seeds_rollout, params, keys) -> list[dict[str, Any]]:
    """Every seed's `evaluation_summary` from ONE compiled program: seeds_rollout =
    `evaluate.over_seeds(make_rollout(...))`, params with a leading seed axis [S, ...], keys [E, 2]
    shared by every seed. The results leave the device once, then split per seed on the host."""
    res = jax.device_get(seeds_rollout(params, keys))
    n_seeds = int(np.shape(res["success"])[0])
    delay = getattr(seeds_rollout, "delay", None)
    return [evaluation_summary(prep, {k: v[s] for k, v in res.items()}, delay) for s in range(n_seeds)]


def obs_names(env, keys: tuple) -> list[str]:
    """'field[i]' names of the policy's observation dimensions, in order."""
    return [f"{k}[{i}]" for k in keys for i in range(env.obs_slices()[k].stop - env.obs_slices()[k].start)]


def evaluation_summary(prep: Prepared, rollout_out, delay: dict | None = None) -> dict[str, Any]:
    """`stats.summarize` plus the closed-loop input-range report of the policy's observations; with
    `delay` (a rollout's `.delay`, `latency.resolve`'s record) the inference delay it ran with and the
    latency that set it."""
    res = jax.device_get(rollout_out)
    summary = stats.summarize(res)
    if delay is not None:
        summary.update(delay)
    if "obs_min" in res:
        report = stats.obs_range_report(res["obs_min"][:, prep.obs_index], res["obs_max"][:, prep.obs_index],
                                           prep.normalizers["obs"], obs_names(prep.env, prep.obs_keys))
        summary["obs_range"] = {"worst": report["worst"], "worst_max_abs": report["worst_max_abs"],
                                "episodes_outside_any": report["episodes_outside_any"],
                                "max_abs": {k: v["max_abs"] for k, v in report["per_dim"].items()}}
    return summary


def load_teacher(cfg: config_lib.ExperimentConfig, obs_spec, action_dim: int):
    """EMA parameters (seed 0) of the teacher run a distilled method needs, or None for other methods."""
    needed = registry.teacher_name(cfg.policy_name)
    if needed is None:
        if cfg.teacher_checkpoint:
            raise ValueError(f"teacher_checkpoint is set but policy {cfg.policy_name!r} is not distilled")
        return None
    if not cfg.teacher_checkpoint:
        raise ValueError(f"policy {cfg.policy_name!r} is distilled from a {needed!r} run: pass --teacher.checkpoint=PATH")
    path = pathlib.Path(cfg.teacher_checkpoint)
    arrays, meta = checkpoint.load(path)
    tcfg = config_lib.from_dict(meta["config"])
    if tcfg.train.sweep:
        raise ValueError(f"{path} is a sweep of {tcfg.train.members} models (train.sweep); a student distils ONE "
                         "teacher: train the teacher without train.sweep")
    if tcfg.policy_name != needed:
        raise ValueError(f"{path} is a {tcfg.policy_name!r} run; {cfg.policy_name!r} needs a {needed!r} teacher")
    if tcfg.task.name != cfg.task.name:
        raise ValueError(f"{path} was trained on {tcfg.task.name!r}, not {cfg.task.name!r}")
    if isinstance(cfg.policy, Distilled):
        student_view, teacher_run = (config_lib.to_dict(backbone_fields(c)) for c in (cfg.policy, tcfg.policy))
        if student_view != teacher_run:
            diffs = checkpoint.config_differences(student_view, teacher_run)
            raise ValueError(f"{path}: the teacher run's policy differs from policy.teacher in {diffs}; "
                             f"give the student the teacher's settings (e.g. the same --policy.network.* overrides)")
    teacher = registry.make_policy(tcfg.policy_name, tcfg.policy, obs_spec, action_dim)
    state = restore_state(arrays, teacher, tcfg.train, where=str(path))
    log(f"teacher: {tcfg.policy_name} from {path} (step {meta['step']})")
    return _seed_params(state, 0)


def sweep_values(cfg: config_lib.ExperimentConfig, swept) -> list[dict[str, Any]]:
    """A swept run's value combinations for its per-value best checkpoints (`progress.Checkpointer`):
    [{'members': [indices], 'values': {name: value}, 'config': the unswept config dict (that value, its
    seeds, no sweep)}], value-major as the members train."""
    out = []
    seeds = cfg.train.seeds
    for i, combo in enumerate(swept.combinations()):
        one = sweep_lib.member_config(swept, cfg, {"values": combo})
        one = dataclasses.replace(one, train=dataclasses.replace(one.train, sweep=()))
        out.append({"members": list(range(i * seeds, (i + 1) * seeds)), "config": config_lib.to_dict(one),
                    "values": sweep_lib.plain_values(combo)})
    return out


def restore_state(arrays, policy, train_cfg, *, where: str) -> train.TrainState:
    """The TrainState stored in a checkpoint's arrays (as returned by `checkpoint.load(path)`)."""
    shapes = jax.eval_shape(lambda: train.init_states(policy, train_cfg, jax.random.PRNGKey(0)))
    state_arrays = {k: v for k, v in arrays.items() if k.startswith("state/")}
    return checkpoint.unflatten({"state": shapes}, state_arrays, where=where)["state"]


def _seed_params(state: train.TrainState, s: int):
    return jax.tree.map(lambda x: x[s], state.ema.params)


def resume_differences(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Dotted keys of the state-shaping sections (config.STATE_SECTIONS) that differ between a saved run's
    config and the current one (both `config.to_dict` views).

    The saved config is read back through `from_dict` first, so a setting added to the code after the
    run was saved counts as its default: only a current value that differs from that default blocks.
    """
    try:
        saved = config_lib.to_dict(config_lib.from_dict(saved))
    except (ValueError, TypeError):
        pass  # a config this build cannot rebuild: compare it as stored
    # the device count splits the same batches differently, it does not change the trained state
    return checkpoint.config_differences({k: saved.get(k) for k in config_lib.STATE_SECTIONS},
                                         {k: current[k] for k in config_lib.STATE_SECTIONS}, ignore=RESUMABLE_CHANGES)


# Settings inside config.STATE_SECTIONS that a resumed run may change.
RESUMABLE_CHANGES = ("train.devices", "train.flat_update")  # neither shapes the saved state


# What a run writes into its directory: a folder holding only these (a start that died before its
# first checkpoint, or generated demos) may be reused without run.overwrite.
RUN_FILES = {"config.json", "normalizers.json", "data.json", "metrics.jsonl", "demos.hdf5", "tensorboard", "results.json",
             "videos", "clock.png", "best.npz", "best.json"}


def eval_delay(cfg: config_lib.ExperimentConfig) -> dict[str, Any]:
    """`latency.resolve` of the run's evaluation without building env or policy: the inference delay in
    control steps (eval.inference_delay, or eval.latency_ms / eval.latency_model at the task's control
    rate) and where it came from. The evaluator (`evaluate.make_rollout`) resolves the same way."""
    import envs

    if cfg.task.name.startswith(ROBOMIMIC_PREFIX):  # no robosuite needed: the rate is in the resolved config
        env_cfg = make_env(cfg).config
    else:
        env_cfg = envs.make_config(cfg.task.name, **dict(cfg.task.env))
    method, nfe = latency.method_of_config(cfg.policy_name, cfg.policy)
    return latency.resolve(cfg.eval, env_cfg, method, nfe)


def check_eval_fits(cfg: config_lib.ExperimentConfig) -> dict[str, Any]:
    """Refuse an evaluation whose executed commands do not fit the chunk: n_obs_steps - 1 + delay +
    n_execute <= horizon, the delay being the converted one when a latency sets it. Returns `eval_delay`."""
    held = backbone_config(cfg.policy)  # a distilled method keeps horizon and history in its teacher's config
    horizon, n_obs = held.horizon, held.n_obs_steps
    resolved = eval_delay(cfg)
    delay = resolved["inference_delay"]
    need = n_obs - 1 + delay + cfg.eval.n_execute
    if need > horizon:
        if "latency" in resolved:
            raise ValueError(f"{latency.describe(resolved)}: eval.n_execute {cfg.eval.n_execute} + delay {delay} from plan "
                             f"index {n_obs - 1} needs {need} commands but the policy's horizon is {horizon}")
        raise ValueError(f"eval.n_execute {cfg.eval.n_execute} + eval.inference_delay {delay} from plan "
                         f"index {n_obs - 1} needs {need} commands but the policy's horizon is {horizon}")
    return resolved


def check_before_writing(cfg: config_lib.ExperimentConfig, run_dir: pathlib.Path) -> None:
    """Refusals that must come before anything is written: an evaluation that cannot fit the chunk,
    and a run directory that holds someone else's files."""
    if cfg.task.name.startswith(ROBOMIMIC_PREFIX) and cfg.train.devices != 1:
        # the evaluation's episodes would be split over the devices by a jitted program (parallel.
        # split_episodes), which cannot trace robosuite's worker processes
        raise ValueError(f"train.devices={cfg.train.devices}: RoboMimic tasks train on one device (their evaluation "
                         "runs in CPU workers); set train.devices=1")
    check_eval_fits(cfg)
    if run_dir.is_file():
        raise ValueError(f"run.out_dir {run_dir} is a file, not a directory")
    if run_dir.is_dir() and not (run_dir / "last.json").exists() and not cfg.run.overwrite:
        foreign = sorted(p.name for p in run_dir.iterdir() if p.name not in RUN_FILES and not p.name.startswith(("ckpt_", "best_value_", "value_")))
        if foreign:
            raise ValueError(f"run.out_dir {run_dir} is not empty and holds no run ({', '.join(foreign[:5])}"
                             f"{' ...' if len(foreign) > 5 else ''}); choose another folder or pass run.overwrite=true")


def _trim_metrics(path: pathlib.Path, step: int) -> int:
    """Drop metrics rows logged after checkpoint `step` (a killed run logged them, the resume redoes them)."""
    if not path.exists():
        return 0
    lines = path.read_text().splitlines()
    keep = []
    for line in lines:
        try:
            row_step = json.loads(line).get("step", 0)
        except json.JSONDecodeError:  # a line cut short by the kill
            continue
        if row_step <= step:
            keep.append(line)
    _io.atomic_write_text(path, "".join(line + "\n" for line in keep))
    return len(lines) - len(keep)


def run(cfg: config_lib.ExperimentConfig) -> dict[str, Any]:
    """Train and evaluate; returns the results dict (also written to run_dir/results.json)."""
    cfg = resolve_task(cfg)
    run_dir = pathlib.Path(cfg.run.out_dir)
    check_before_writing(cfg, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_dict = config_lib.to_dict(cfg)
    previous = checkpoint.latest(run_dir)
    if previous is not None and not cfg.run.resume:
        raise ValueError(
            f"{run_dir} already holds a run (checkpoint {previous.name}); pass run.resume=true to continue it "
            f"or choose another run.out_dir. Nothing was overwritten."
        )
    if previous is not None:
        previous_arrays, meta = checkpoint.load(previous)
        diffs = resume_differences(meta["config"], cfg_dict)
        if diffs:
            raise ValueError(f"cannot resume {run_dir}: the config changed in {diffs}; these settings shape the trained state")

    # several processes (parallel.initialize): all compute, process 0 alone writes the run directory
    main = parallel.is_main_process()
    if jax.process_count() > 1 and cfg.task.demos is None:
        raise ValueError(f"a run over {jax.process_count()} processes needs task.demos=PATH, one file every host "
                         f"reads (`secd demos` writes one): each process would generate its own")
    restored = None if previous is None else normalizers_from_checkpoint(previous_arrays, where=str(previous))
    prep = prepare(cfg, run_dir, normalizers=restored)
    env, policy, planner, info = prep.env, prep.policy, prep.planner, prep.info
    obs_norm, action_norm = prep.normalizers["obs"], prep.normalizers["action"]
    dataset = prep.dataset
    if main:
        _io.atomic_write_text(run_dir / "config.json", json.dumps(cfg_dict, indent=1) + "\n")
        normalizer.save(run_dir / "normalizers.json", {"obs": obs_norm, "action": action_norm})
        # the data provenance now, not only in results.json at the end: a run killed before it finishes
        # still names the demonstrations it learned from (experiments.results reads it)
        _io.atomic_write_text(run_dir / "data.json", json.dumps(info, indent=1, default=str) + "\n")
    swept = None
    if cfg.train.sweep:  # refused before anything trains: fields the method cannot trace, bad values
        swept = sweep_lib.check(sweep_lib.Sweep(cfg.train.sweep), policy)
    log(f"{policy.name}: {info['train_episodes']} train / {info['val_episodes']} val episodes, "
        f"{info['frames']} frames; {cfg.train.seeds} seed(s)"
        + ("" if swept is None else f" x {swept.num_values} swept value combination(s) = {cfg.train.members} models")
        + f", {cfg.train.steps} steps of batch {cfg.train.batch_size}"
        + ("" if restored is None else " (normalisers restored from the checkpoint)"))

    tcfg = cfg.train
    sampler = lambda data, key: data_lib.sample_batch(data, key, tcfg.batch_size, max_offset=tcfg.max_offset)
    history: list[list[dict]] = [[] for _ in range(tcfg.members)]
    if previous is None:
        state = train.init_states(policy, tcfg, jax.random.PRNGKey(cfg.run.seed))
    else:
        state = restore_state(previous_arrays, policy, tcfg, where=str(previous))
        history = meta["metrics"].get("eval_history", history)
        dropped = _trim_metrics(run_dir / "metrics.jsonl", int(meta["step"])) if main else 0
        log(f"resumed from {previous.name} at step {meta['step']}"
            + (f" ({dropped} metrics rows logged after it were dropped)" if dropped else ""))

    seeds_rollout = evaluate.over_seeds(evaluate.make_rollout(env, planner, cfg.eval))
    if tcfg.devices != 1:  # the evaluation's episodes are split over the training's devices
        seeds_rollout = parallel.split_episodes(seeds_rollout, parallel.make_mesh(tcfg.devices))
    eval_keys = evaluate.episode_keys(cfg.eval)
    n_params = policy.param_count(_seed_params(state, 0))
    # a fresh start never appends to rows of an earlier attempt; a resume appends after the trimmed rows
    metrics_log = progress.MetricsLog(
        run_dir / "metrics.jsonl" if main else pathlib.Path(os.devnull), every=cfg.run.log_every,
        append=previous is not None,
        board_dirs=[run_dir / "tensorboard" / f"seed_{s}" for s in range(tcfg.members)] if cfg.run.tensorboard and main else ())
    evaluator = progress.Evaluator(lambda st: evaluate_seeds(prep, seeds_rollout, st.ema.params, eval_keys),
                                   tcfg.members, every=cfg.run.eval_every, metrics_log=metrics_log, log=log,
                                   history=history)
    checkpointer = (progress.Checkpointer(run_dir, every=cfg.run.checkpoint_every, keep_last=cfg.run.keep_last,
                                          config=cfg_dict, normalizers={"obs": obs_norm, "action": action_norm},
                                          evaluator=evaluator, values=None if swept is None else sweep_values(cfg, swept))
                    if main else None)
    stop = progress.StopOnSignal(checkpointer, log=log,  # several processes stop at the same iteration
                                 agree=parallel.any_process if jax.process_count() > 1 else None)
    callback = progress.compose(
        tcfg.steps_per_iter, tcfg.steps,
        metrics_log,
        progress.DivergenceGuard(cfg.run.max_skipped_fraction, every=cfg.run.log_every, log=log, swept=swept is not None),
        evaluator,
        *([checkpointer] if main else []),
        stop)

    t0 = time.time()
    try:
        with stop:  # SIGINT / SIGTERM: checkpoint the iteration that ends, then progress.Interrupted
            state = train.fit(policy, tcfg, dataset, sampler, state, callback=callback,
                              progress=cfg.run.progress and main)
    finally:  # a diverged or interrupted run keeps every row written so far
        metrics_log.close()
    train_seconds = time.time() - t0

    per_seed = [stats.training_report(h) for h in history]
    results = {
        "task": cfg.task.name,
        "policy": policy.name,
        "nfe": policy.nfe,
        "parameters": n_params,
        "data": info,
        "train_seconds": train_seconds,
        "steps": int(jax.device_get(state.step)[0]),
        "skipped_updates": np.asarray(jax.device_get(state.skipped)).tolist(),
        "per_seed": per_seed,
        "across_seeds": stats.seeds_report(per_seed),
        "final_eval": [h[-1] for h in history],
        "device": str(jax.devices()[0]),
    }
    if swept is not None:  # per_seed is per member; across_seeds then mixes values: per_value does not
        results["sweep"] = sweep_lib.results_by_value(swept, tcfg.seeds, per_seed)
    if not main:
        return results
    if cfg.run.videos and swept is None:
        results["media"] = media.episode_media(cfg, env, planner, _seed_params(state, 0), run_dir)
        if "video_error" in results["media"]:
            log(f"videos skipped: {results['media']['video_error']}")
    elif cfg.run.videos:  # a sweep: each value's first seed, in value_<i>/ (videos/, clock.png)
        results["media"] = {"per_value": []}
        render_videos, rollouts = True, {}  # one compiled rollout for every value
        for i, values in enumerate(swept.combinations()):
            out = media.episode_media(cfg, env, planner, _seed_params(state, i * tcfg.seeds), run_dir / f"value_{i}",
                                      render_videos=render_videos, rollouts=rollouts)
            results["media"]["per_value"].append({"values": sweep_lib.plain_values(values), **out})
            if "video_error" in out and render_videos:
                log(f"videos skipped: {out['video_error']}")
                render_videos = False  # no GL backend: the other values get their clock plots alone
    _io.atomic_write_text(run_dir / "results.json", json.dumps(results, indent=1, default=float) + "\n")
    if stop.requested:  # it came during the last iteration: the run finished, but the caller was asked to stop
        raise progress.Interrupted(results["steps"], stop.requested, finished=True)
    return results
