"""Experiment configuration: frozen dataclasses, task presets and dotted command-line overrides.

    cfg = preset("cup_place")
    cfg = apply_overrides(cfg, ["policy.variant=B", "train.seeds=3", "policy.network.down_dims=[64,128]"])
    to_dict(cfg) -> nested plain dict (saved beside every checkpoint and results file)

Values are parsed as Python/JSON literals ([64, 128], 1e-4, true/True, null/None) and coerced to the
field's current type; unknown keys raise ValueError listing the valid ones.
"""

from __future__ import annotations

import ast
import dataclasses
import json
from typing import Any, Mapping, Sequence

from envs.demos import DEMO_NOISE, GRASP_LABELS, POST_SUCCESS_STEPS
from envs.experts import MAX_GRASP_OFFSET
from secd_jax import _validate as V
from secd_jax.evaluate import EvalConfig
from secd_jax.policies.base import BACKBONE_FIELDS, Distilled, NetworkConfig, map_backbone
from secd_jax.policies.secd import SECDConfig
from secd_jax.train import TrainConfig


ACTION_REPRS = ("delta", "setpoint")


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """name: registered env; env: env config overrides as (field, value) pairs; demos: HDF5 path
    (None = generate `num_demos` expert demonstrations into the run directory); obs_keys: obs fields the
    policy sees (None = every field of the env's observation, in its order); demo_noise: the scripted
    expert's noise scale for generated demonstrations (`envs.experts`: per-episode parameters and step
    noise; 0 = deterministic, 1 = the expert's full scale; default `envs.demos.DEMO_NOISE` = 0.3, which
    says what it was measured on).

    obs_min_range / action_min_range: the range floor of the min-max normalisers (`normalizer.fit`'s
    min_range, in the data's units: metres, m/s, rotation-matrix entries, gripper closure). A dimension
    that barely varies in the demonstrations (the TCP rotation entries, which the experts hold fixed and
    contact jitters by ~1e-3) would otherwise be scaled by ~2000, so that a milliradian of tilt in
    closed loop drives the policy's input far outside its training range; 0 = Diffusion Policy's rule.

    demo_post_success: control steps each generated demonstration keeps after its first success (the
    expert releasing the cup and retreating); 0 ends it at the success, one step after the release, so
    no demonstration shows what follows a placement and a policy that sets the cup down a step early or
    late parks there, holding it (measured in the README's Task results).

    demo_perturb: DART perturbation of the generated demonstrations (`secd demos --perturb`,
    `envs.demos.perturbed_expert`): the env is stepped with the expert's TCP command plus perturb * N(0, 1)
    (units of the action range, held envs.demos.PERTURB_HOLD control steps) while the file records the
    expert's own command, so the data shows it correcting the off-course states a learned policy's
    errors lead to. 0 = none (measured on the quickstart, 0.07 made it worse: README, Task results).

    demo_grasp_offset: the generated demonstrations grasp each cup off its axis by a uniform draw in
    +- this (m, across the fingers) and place it compensating (`secd demos --grasp-offset`,
    `envs.experts.make_expert`). A learned policy's grasp lands off-centre and the placement must
    correct for where the cup sits in the fingers; on-axis demonstrations never show that. Measured on
    the CPU at 1.5 cm it did not pay with either labelling (README, Task results), so it stays 0.
    demo_grasp_labels: 'centred' labels those demonstrations with the on-axis expert's actions (DART for
    the grasp: `envs.demos.perturbed_expert`), 'executed' with the off-axis expert's own.

    action_repr: what the policy's position commands mean. 'delta' = the env's own action (set-point
    increments, dpos in [-1, 1]); 'setpoint' = the absolute TCP set-point each command asks for, in
    metres (`envs.gripper.setpoint_actions`; the evaluator turns each executed one back into the env's
    increment from the set-point it is applied to, `envs.gripper.delta_action`). Needs an env that
    observes `tcp_setpoint` (both gripper tasks). Diffusion Policy's position-vs-velocity study found
    absolute position commands better for chunked policies: errors of a chunk of increments accumulate.
    """

    name: str = "cup_place"
    env: tuple[tuple[str, Any], ...] = ()
    demos: str | None = None
    num_demos: int = 100
    demo_seed: int = 0
    demo_noise: float = DEMO_NOISE
    obs_keys: tuple[str, ...] | None = None
    obs_min_range: float = 0.05
    action_min_range: float = 0.05
    action_repr: str = "setpoint"
    demo_post_success: int = POST_SUCCESS_STEPS
    demo_perturb: float = 0.0
    demo_grasp_offset: float = 0.0
    demo_grasp_labels: str = "centred"

    def __post_init__(self):
        if isinstance(self.env, Mapping):
            object.__setattr__(self, "env", tuple(sorted(self.env.items())))
        object.__setattr__(self, "env", tuple(tuple(p) for p in self.env))
        V.check_int("task.num_demos", self.num_demos, min_value=1)
        V.check_float("task.demo_noise", self.demo_noise, low=0.0, high=10.0)
        V.check_float("task.obs_min_range", self.obs_min_range, low=0.0)
        V.check_float("task.action_min_range", self.action_min_range, low=0.0)
        V.check_int("task.demo_post_success", self.demo_post_success, min_value=0)
        V.check_float("task.demo_perturb", self.demo_perturb, low=0.0, high=2.0)
        V.check_float("task.demo_grasp_offset", self.demo_grasp_offset, low=0.0, high=MAX_GRASP_OFFSET)
        if self.demo_grasp_labels not in GRASP_LABELS:
            raise ValueError(f"task.demo_grasp_labels must be one of {', '.join(GRASP_LABELS)}; got {self.demo_grasp_labels!r}")
        if self.action_repr not in ACTION_REPRS:
            raise ValueError(f"task.action_repr must be one of {', '.join(ACTION_REPRS)}; got {self.action_repr!r}")
        if self.obs_keys is not None:
            object.__setattr__(self, "obs_keys", tuple(self.obs_keys))


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """out_dir: run directory; eval_every / checkpoint_every / log_every in host iterations
    (each = train.steps_per_iter optimiser steps); keep_last checkpoints; seed: root key;
    videos: episodes rendered at the end (0 = none); resume: continue from out_dir's last checkpoint;
    tensorboard: also write the metrics as TensorBoard event files under out_dir/tensorboard/seed_<s>;
    overwrite: start a new run in an out_dir that holds files which are not a run's (refused otherwise);
    max_skipped_fraction: stop with an error once more than this fraction of a seed's updates were
    skipped as non-finite (a diverged run; its checkpoints stop at the last healthy one).
    coordinator / num_processes / process_id: a run over several hosts (`secd_jax.parallel.initialize`):
    the coordinator's host:port, the process count and this process's index (None = JAX's
    JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, else one process); with
    train.devices=auto the batch is split over every device of every process."""

    out_dir: str = "runs/quickstart"
    seed: int = 0
    log_every: int = 1
    eval_every: int = 10
    checkpoint_every: int = 10
    keep_last: int = 3
    videos: int = 2
    resume: bool = False
    progress: bool = True
    tensorboard: bool = True
    overwrite: bool = False
    max_skipped_fraction: float = 0.5
    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None

    def __post_init__(self):
        V.check_float("run.max_skipped_fraction", self.max_skipped_fraction, low=0.0, high=1.0)
        if self.num_processes is not None:
            V.check_int("run.num_processes", self.num_processes, min_value=1)
        if self.process_id is not None:
            V.check_int("run.process_id", self.process_id, min_value=0)
            if self.num_processes is not None and self.process_id >= self.num_processes:
                raise ValueError(f"run.process_id={self.process_id} must be below run.num_processes={self.num_processes}")
        for name in ("log_every", "eval_every", "checkpoint_every", "keep_last"):
            V.check_int(f"run.{name}", getattr(self, name), min_value=1)
        V.check_int("run.videos", self.videos, min_value=0)
        V.check_int("run.seed", self.seed, min_value=0)


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """teacher_checkpoint: for distilled methods ('onedp' from a 'dp' run, 'cp' from an 'edm' run), the
    teacher run's checkpoint; its EMA parameters (seed 0) are frozen inside the student policy."""

    task: TaskConfig = TaskConfig()
    policy_name: str = "secd"
    policy: Any = SECDConfig()
    teacher_checkpoint: str | None = None
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    run: RunConfig = RunConfig()


# Sections whose change makes a checkpoint unusable for --resume (eval/run settings may change).
STATE_SECTIONS = ("task", "policy_name", "policy", "teacher_checkpoint", "train")


def preset(name: str) -> ExperimentConfig:
    """Task presets. 'quickstart' is the README's small CPU job; the task names give paper-size runs."""
    # Sized for a 2-core CPU (about 10 minutes end to end); the task presets below are the paper's sizes.
    small_net = NetworkConfig(down_dims=(32, 64), embed_dim=32, n_groups=8)
    if name == "quickstart":
        # Cup Place with the cup and coaster start regions narrowed from 12 x 24 cm to 2 x 2 cm: on 2 CPU
        # cores the full task's spread of start states is not learned in minutes (see the README's
        # Measured section); the narrowed task still needs the whole grasp-carry-place-release sequence.
        # 3000 steps: with the demos' expert noise at 0.3 (the default, envs.demos.DEMO_NOISE) the
        # 5000-step job was at 0.93 after 1000 steps and ended at 0.90
        # (experiments/results/diagnostics/quickstart_demo_noise_cpu.json).
        # curve_head_init 'default' as the cup_place preset: the step-3000 policy scored 0.978 against
        # 0.902 with the paper's zero head on the same 500 fresh episodes
        # (experiments/results/diagnostics/quickstart_curve_head_init_cpu.json).
        return ExperimentConfig(
            task=TaskConfig(name="cup_place", num_demos=64,
                            env=(("coaster_region", (0.15, 0.17, -0.01, 0.01)), ("cup_region", (-0.09, -0.07, -0.01, 0.01)))),
            policy=SECDConfig(variant="D", num_candidates=8, network=small_net, curve_head_init="default"),
            train=TrainConfig(steps=3000, batch_size=32, steps_per_iter=100, lr=3e-3, warmup=100),
            eval=EvalConfig(num_episodes=100),
            run=RunConfig(out_dir="runs/quickstart", eval_every=10, checkpoint_every=10, videos=2),
        )
    if name == "cup_place":
        # The SECD paper's simulation network, optimiser and batch, with the recipe measured best on one
        # H200 (experiments/results/cup_place_3seeds_gpu_h200.json, SECD-D 3 seeds: best 0.998 +- 0.002,
        # final-five mean 0.991):
        # - curve_head_init = 'default' (PyTorch's Linear init) instead of the paper's zero init. With a
        #   zero curve head every latent starts at the same chunk, the K candidates are collapsed, and a
        #   collapsed state is absorbing for the estimator with one positive (see the README's notes on
        #   the method): the same recipe with the zero head reached 0.923 +- 0.029
        #   (cup_place_lambda_gpu_h100.json) and fell after 4000-5000 steps; with the default init it
        #   holds 0.99-1.00 from step 4000 to the end (cup_place_screen2_gpu_h200.json: 1.000, one seed);
        # - 2500 expert demos (1000 reached as much, cup_place_screen_gpu_h100.json; the paper's 200 less,
        #   cup_place_gpu_h200.json);
        # - an 8000-step schedule with an evaluation of 1000 episodes and a checkpoint every 1000 steps;
        # - lambda_clock = lambda_curve = 0.1 against the paper's 1, and latent_scale = 0 at evaluation:
        #   both were chosen with the zero head (0.932 against 0.898 and 0.923 against 0.905,
        #   cup_place_screen_gpu_h100.json and cup_place_lambda_gpu_h100.json) and kept, so the recipe
        #   stays the one measured; with the default head their effect is not measured. They apply to
        #   every SECD variant under this preset (and lambda_curve to B).
        # Other methods get their own recipe on this preset from PRESET_METHOD_RECIPES.
        return ExperimentConfig(
            task=TaskConfig(name=name, num_demos=2500),
            policy=SECDConfig(variant="D", lambda_clock=0.1, lambda_curve=0.1, latent_scale=0.0,
                              curve_head_init="default"),
            train=TrainConfig(steps=8000, batch_size=100, steps_per_iter=500),
            eval=EvalConfig(num_episodes=1000),
            run=RunConfig(out_dir=f"runs/{name}", eval_every=2, checkpoint_every=2),
        )
    if name == "conveyor_cup":
        # The paper's network, optimiser and batch with the data and schedule measured on one H100
        # (experiments/results/conveyor_cup_3seeds_gpu_h100.json, SECD-D 3 seeds: 0.975 +- 0.004, best at
        # step 2500): 1000 expert demos, 5000 steps, 1000 evaluation episodes and a checkpoint every 2500.
        return ExperimentConfig(
            task=TaskConfig(name=name, num_demos=1000),
            train=TrainConfig(steps=5000, batch_size=100, steps_per_iter=500),
            eval=EvalConfig(num_episodes=1000),
            run=RunConfig(out_dir=f"runs/{name}", eval_every=5, checkpoint_every=5),
        )
    if name in ROBOMIMIC_PRESETS:
        # The SECD paper's RoboMimic protocol (state-based, Table 2): 2 observation steps and 16 predicted
        # actions (the policy's defaults), 8 executed, batch 100, AdamW 1e-4, 100 rollouts per evaluation
        # at the task's horizon. The paper evaluates every 50 epochs; an epoch is dataset-sized, so the
        # preset fixes steps instead: every 5000 steps is 50 epochs of a PH-sized dataset of ~10k windows
        # (Lift, Can; adjust run.eval_every for another size). The dataset is task.demos=PATH.hdf5.
        from envs import robomimic

        task = name[len("robomimic_"):]
        return ExperimentConfig(
            task=TaskConfig(name=f"{robomimic.PREFIX}{task}", obs_keys=robomimic.default_obs_keys(task),
                            action_repr="delta"),
            train=TrainConfig(steps=100_000, batch_size=100, lr=1e-4, steps_per_iter=500),
            eval=EvalConfig(num_episodes=100, n_execute=8),
            run=RunConfig(out_dir=f"runs/{name}", eval_every=10, checkpoint_every=10, videos=0),
        )
    raise ValueError(f"unknown preset {name!r}; presets: quickstart, cup_place, conveyor_cup, "
                     f"{', '.join(ROBOMIMIC_PRESETS)}")


ROBOMIMIC_PRESETS = ("robomimic_lift", "robomimic_can", "robomimic_square", "robomimic_transport")

# A preset's recipe for a method other than its own family: overrides applied by `from_preset` when the
# preset is used with that family (`policy_name=...`), before the user's own overrides (which win).
# The diffusion families train slower than SECD on both tasks, so they get 25000 steps, evaluated and
# checkpointed every 2500 (5 iterations of the presets' 500 steps: a user who changes
# train.steps_per_iter changes that period):
# - cup_place + dp: 0.26 / 0.61 / 0.76 / 0.85 at 2500 / 5000 / 7500 / 10000 steps, 0.995 +- 0.001 at
#   25000 on 3 seeds (experiments/results/cup_place_3seeds_gpu_h200.json);
# - conveyor_cup + dp: 0.12 and 0.61 at 2500 and 5000 (3 seeds, still rising like Cup Place's curve), and
#   + edm (CP's teacher, the same kind of denoiser): 0.49 and 0.74 (experiments/results/diagnostics/
#   conveyor_diffusion_5000_steps_gpu_h100.json). EDM follows DP's recipe on cup_place too (not measured
#   there). The distilled students (onedp, cp) keep the presets' steps: their teachers did the long part.
DIFFUSION_RECIPE = ("train.steps=25000", "run.eval_every=5", "run.checkpoint_every=5")
PRESET_METHOD_RECIPES: dict[str, dict[str, tuple[str, ...]]] = {
    "cup_place": {"dp": DIFFUSION_RECIPE, "edm": DIFFUSION_RECIPE},
    "conveyor_cup": {"dp": DIFFUSION_RECIPE, "edm": DIFFUSION_RECIPE},
}


def from_preset(name: str, overrides: Sequence[str] = ()) -> ExperimentConfig:
    """`preset(name)` with `overrides` applied (`apply_overrides`), after the preset's own recipe for the
    method the overrides select (PRESET_METHOD_RECIPES; the last `policy_name=` decides, else the preset's
    family). The CLI and the experiment grids build every config through here."""
    base = preset(name)
    family = base.policy_name
    for item in overrides:
        if parse_override(item, "override")[0] == "policy_name":
            family = item.split("=", 1)[1]  # the raw text, as `apply_overrides` takes it
    recipe = PRESET_METHOD_RECIPES.get(name, {}).get(family, ())
    return apply_overrides(base, list(recipe) + list(overrides))


def to_dict(cfg: Any) -> Any:
    """A nested plain-data view of a config (dataclasses -> dicts, tuples -> lists)."""
    if dataclasses.is_dataclass(cfg):
        out = {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
        out["__class__"] = type(cfg).__name__
        return out
    if isinstance(cfg, (tuple, list)):
        return [to_dict(x) for x in cfg]
    if isinstance(cfg, Mapping):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    return cfg


def parse_override(item: str, flag: str = "override") -> tuple[str, Any]:
    """'a.b=value' -> ('a.b', parsed value): the ONE parser of `key=value` settings (the CLI's config
    overrides and `secd demos --set`). Values: Python/JSON literals, true/false/null, else the string."""
    if "=" not in item:
        raise ValueError(f"{flag} {item!r} must look like key=value")
    key, text = item.split("=", 1)
    return key.strip().lstrip("-"), _parse_value(text)


def _parse_value(text: str) -> Any:
    lowered = text.strip()
    for literal in (lowered, lowered.replace("true", "True").replace("false", "False").replace("null", "None")):
        try:
            return ast.literal_eval(literal)
        except (ValueError, SyntaxError):
            continue
    try:
        return json.loads(lowered)
    except json.JSONDecodeError:
        return text


def _coerce(name: str, current: Any, value: Any) -> Any:
    if current is None or value is None:
        return tuple(value) if isinstance(value, list) else value
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
        raise ValueError(f"{name} must be true or false; got {value!r}")
    if isinstance(current, int) and not isinstance(current, bool):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ValueError(f"{name} must be an integer; got {value!r}")
    if isinstance(current, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ValueError(f"{name} must be a number; got {value!r}")
    if isinstance(current, tuple):
        if isinstance(value, dict):  # a {key: value} setting stored as pairs (train.sweep, train.lr_groups)
            return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in value.items())
        if isinstance(value, (list, tuple)):
            return tuple(tuple(v) if isinstance(v, list) else v for v in value)
        raise ValueError(f"{name} must be a list like [1, 2]; got {value!r}")
    if isinstance(current, str):
        return str(value)
    return value


def replace_path(cfg: Any, path: Sequence[str], value: Any, full: str) -> Any:
    if not dataclasses.is_dataclass(cfg):
        raise ValueError(f"cannot set {full!r}: {'.'.join(path)} is below a plain value")
    head, rest = path[0], path[1:]
    names = [f.name for f in dataclasses.fields(cfg)]
    if head not in names and head in BACKBONE_FIELDS and isinstance(cfg, Distilled):
        # A distilled method (cp, onedp) keeps its backbone in its teacher's config: `policy.network.*`
        # (and horizon, n_obs_steps) mean the same thing for every method.
        return map_backbone(cfg, lambda held: replace_path(held, path, value, full))
    if head not in names:
        raise ValueError(f"unknown config key {full!r}; {type(cfg).__name__} has: {', '.join(names)}")
    current = getattr(cfg, head)
    new = replace_path(current, rest, value, full) if rest else _coerce(full, current, value)
    return dataclasses.replace(cfg, **{head: new})


def apply_overrides(cfg: ExperimentConfig, overrides: Sequence[str]) -> ExperimentConfig:
    """Apply 'a.b.c=value' strings in order. `policy_name=X` first swaps in X's default config and the
    method's own training defaults (`registry.train_defaults`), and `task.name=Y` for another task drops
    the base config's `task.env` settings (they are the old task's fields, e.g. the quickstart's narrowed
    Cup Place start regions); the other overrides, `task.env.*` included, then apply on top."""
    items = []
    for item in overrides:
        key, _ = parse_override(item, "override")
        items.append((key, item.split("=", 1)[1]))
    for key, text in items:
        if key == "task.name" and _parse_value(text) != cfg.task.name:
            cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, env=()))
        if key == "policy_name":
            from secd_jax.policies import registry

            cfg = dataclasses.replace(cfg, policy_name=text, policy=registry.default_config(text, like=cfg.policy),
                                      train=dataclasses.replace(cfg.train, **registry.train_defaults(text)))
    for key, text in items:
        if key == "policy_name":
            continue
        if key.startswith("task.env."):
            field = key[len("task.env."):]
            env = dict(cfg.task.env)
            env[field] = _parse_value(text)
            cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, env=tuple(sorted(env.items()))))
            continue
        cfg = replace_path(cfg, key.split("."), _parse_value(text), key)
    return cfg


def _config_classes() -> dict[str, type]:
    from secd_jax.policies import registry  # every family's config class (imported lazily: it imports every family)

    return {c.__name__: c for c in (ExperimentConfig, TaskConfig, RunConfig, TrainConfig, EvalConfig, *registry.config_classes())}


# Settings whose default changed after runs had been saved without them: a saved config that lacks one
# was trained with the value here, not with today's default. (A setting added with the behaviour older
# runs already had needs no entry: its default is that behaviour.)
SAVED_BEFORE_FIELD = {("TaskConfig", "action_repr"): "delta", ("TaskConfig", "demo_post_success"): 0,
                      ("TaskConfig", "demo_noise"): 1.0}


def from_dict(d: Any) -> Any:
    """Inverse of `to_dict` (lists become tuples inside dataclasses); see SAVED_BEFORE_FIELD."""
    if isinstance(d, Mapping) and "__class__" in d:
        classes = _config_classes()
        name = d["__class__"]
        if name not in classes:
            raise ValueError(f"unknown config class {name!r} in a saved config")
        cls = classes[name]
        fields = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: from_dict(v) for k, v in d.items() if k in fields}
        for (cls_name, field), value in SAVED_BEFORE_FIELD.items():
            if cls_name == name and field not in d:
                kwargs[field] = value
        return cls(**kwargs)
    if isinstance(d, list):
        return tuple(from_dict(x) for x in d)
    if isinstance(d, Mapping):
        return {k: from_dict(v) for k, v in d.items()}
    return d
