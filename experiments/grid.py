"""Declarative experiment grids: a spec -> one run directory per cell -> tables, plots and a results file.

    secd grid run SPEC [--only CELL[,CELL...]] [--max-cells N]   # resumable; teachers first
                  [--placement sequential|per-device|shard] [--workers N]
    secd grid status SPEC
    secd grid report SPEC [--out DIR] [--results PATH] [--device TEXT]

A spec is a JSON file, or a Python file whose module-level `GRID` is the same dict:

    {"name": "tiny",                          # default: the file's stem
     "preset": "quickstart",                  # secd_jax.config.preset
     "base": ["policy.network.down_dims=[8,16]", "train.steps=4"],   # dotted overrides of every cell
     "seeds": 2,                              # train.seeds: trained together (vmap) in one program
     "axes": {"task": {"narrow": ["task.name=cup_place"]},
              "method": ["secd-D", "dp-ddim16"],      # or {"secd-D": [extra overrides], ...}
              "train.lr": [1e-3, 3e-3]},              # a dotted key with a list of values: one override each
     "eval": {"delay2": ["eval.inference_delay=2"], "belt": ["task.env.belt_speed=0.35"],
              "robot": {"overrides": ["eval.latency_model=paper_robot"], "where": {"task": ["narrow"]}}},
     "out_dir": "runs/grids/tiny",            # default: runs/grids/<name>
     "notes": "free text: why the cells are sized as they are"}

Cells are the product of the axes; a cell's id joins its labels in axis order ("narrow__secd-D__0.001")
and names its run directory `<out_dir>/<id>`. An axis label's overrides may choose the cell's preset
(`"task": {"cup_place": ["preset=cup_place"], ...}`: each task its own recipe, and
PRESET_METHOD_RECIPES for each method on it); the spec's `preset` is the default. The `method` axis takes the results schema's names
(METHODS), each with its own overrides; a cell's `task` is its `task` axis label, else `task.name`.
Distilled methods get a teacher cell (cp <- edm, onedp <- dp): the cell of the same coordinates whose
method is of the teacher's family, or an implicit one (`dp-ddim16`, `edm`) run only as a teacher; the
student's `teacher_checkpoint` is the teacher cell's best.npz. Eval conditions are evaluation-only
(`eval.*`, `task.env.*` that keep the observation and action shapes): each is run over a finished
cell's best.npz, every seed in one program, into `<cell dir>/eval_<condition>.json`. A condition given
as {"overrides": [...], "where": {axis: [labels]}} applies only to the cells whose labels match (e.g.
the conveyor's latency conditions). A latency condition (`eval.latency_ms`, `eval.latency_model`, see
`secd_jax.latency`) is checked against every cell it applies to when the spec is built (its method
in the latency model, the converted delay within the chunk), and its eval file and report rows carry
the delay it used and the latency behind it. Cells of the same
demonstration settings share one generated demonstrations file (`<out_dir>/demos/`).

`run` skips a cell whose results.json holds its full step count and whose conditions are evaluated,
resumes an interrupted one from its newest checkpoint (`run.resume=true`), and runs one cell at a time
in this process through `secd_jax.experiment.run` (`--placement sequential`, the default). With
`--placement shard` each cell trains data-parallel over every device (`train.devices=auto`); with
`--placement per-device` independent cells run side by side, one worker process per local device that
sees that device alone (`run_per_device`: a student starts when its teacher has finished); with
`--cells-per-device N`, N workers share each GPU, each with 1/N of the memory JAX may take.
`report` reads only the run directories: markdown
and CSV tables (mean +- std across seeds, the pooled Wilson interval, NFE), a PNG of success per method
and task with intervals, the learning curves, and `experiments/results/<name>.json` in the schema of
`experiments.results` (whose `cell_from_run` reads each cell).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import fcntl
import hashlib
import importlib.util
import io
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Mapping, Sequence

import numpy as np

from experiments import results as results_lib
from secd_jax import latency

# The results schema's method names -> the overrides that select them. The family switch (first) is
# left out when the preset already is that family, so the preset's own settings of it are kept.
METHODS: dict[str, tuple[str, ...]] = {
    "secd-A": ("policy_name=secd", "policy.variant=A"),
    "secd-B": ("policy_name=secd", "policy.variant=B"),
    "secd-C": ("policy_name=secd", "policy.variant=C"),
    "secd-D": ("policy_name=secd", "policy.variant=D"),
    "dp-ddim16": ("policy_name=dp", "policy.sampler=ddim", "policy.num_inference_steps=16"),
    "dp-ddpm100": ("policy_name=dp", "policy.sampler=ddpm", "policy.num_train_steps=100"),
    "flow-9": ("policy_name=flow", "policy.num_inference_steps=9"),
    "mp1": ("policy_name=mp1",),
    "idp": ("policy_name=idp",),
    "mip": ("policy_name=mip",),
    "cp": ("policy_name=cp",),
    "onedp-s": ("policy_name=onedp", "policy.variant=S"),
    "onedp-d": ("policy_name=onedp", "policy.variant=D"),
}
# Methods run only as a teacher of a distilled method when the grid's method axis has none of its family.
TEACHER_METHODS: dict[str, tuple[str, ...]] = {"edm": ("policy_name=edm",)}
IMPLICIT_TEACHER = {"dp": "dp-ddim16", "edm": "edm"}
GRID_MANAGED = ("run.out_dir", "run.resume", "train.seeds", "teacher_checkpoint", "policy_name")
_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def _family(method: str) -> str:
    overrides = METHODS.get(method) or TEACHER_METHODS[method]
    return overrides[0].split("=", 1)[1]


def _check_overrides(where: str, items: Any) -> tuple[str, ...]:
    if isinstance(items, str) or not isinstance(items, Sequence):
        raise ValueError(f"{where} must be a list of 'key=value' override strings; got {items!r}")
    out = []
    for item in items:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"{where}: override {item!r} must look like section.field=value")
        key = item.split("=", 1)[0].strip().lstrip("-")
        if key in GRID_MANAGED or key == "policy":
            raise ValueError(f"{where}: {key!r} is set by the grid (run.out_dir, run.resume, train.seeds from 'seeds', "
                             "the method from the 'method' axis, teacher_checkpoint from the teacher cell)")
        out.append(item[2:] if item.startswith("--") else item)
    return tuple(out)


def _check_label(where: str, label: Any) -> str:
    label = str(label)
    if not _LABEL.match(label) or "__" in label:
        raise ValueError(f"{where}: label {label!r} must be letters, digits, '_', '.', '+', '-' (no '__'; it names a folder)")
    return label


@dataclasses.dataclass(frozen=True)
class Axis:
    """A named axis: labels, each with the dotted overrides that make its value. For the 'method' axis
    the labels are METHODS names and the overrides are extras applied after the method's own."""

    name: str
    labels: tuple[str, ...]
    overrides: tuple[tuple[str, ...], ...]

    def __post_init__(self):
        _check_label("axis name", self.name.replace(".", "_"))
        if not self.labels:
            raise ValueError(f"axis {self.name!r} has no values")
        if len(self.labels) != len(self.overrides):
            raise ValueError(f"axis {self.name!r}: {len(self.labels)} labels for {len(self.overrides)} override lists")
        if len(set(self.labels)) != len(self.labels):
            raise ValueError(f"axis {self.name!r} repeats a label: {list(self.labels)}")
        for label, ov in zip(self.labels, self.overrides):
            _check_label(f"axis {self.name!r}", label)
            _check_overrides(f"axis {self.name!r} value {label!r}", ov)
            if self.name == "method" and label not in METHODS:
                raise ValueError(f"axis 'method': unknown method {label!r}; methods: {', '.join(METHODS)}")

    @classmethod
    def parse(cls, name: str, value: Any) -> "Axis":
        """{label: [overrides]} (a 'method' axis also takes a list of method names; a dotted axis name a
        list of values, each the override `name=value`)."""
        if isinstance(value, Mapping):
            return cls(name, tuple(str(k) for k in value), tuple(_check_overrides(f"axis {name!r} value {k!r}", v)
                                                                 for k, v in value.items()))
        if isinstance(value, Sequence) and not isinstance(value, str):
            if name == "method":
                return cls(name, tuple(str(v) for v in value), tuple(() for _ in value))
            if "." in name:
                return cls(name, tuple(_label_of(v) for v in value), tuple((f"{name}={json.dumps(v)}",) for v in value))
        raise ValueError(f"axis {name!r} must be {{label: [overrides]}}"
                         + (" or a list of values (its name is a dotted key)" if "." in name else "")
                         + (" or a list of method names" if name == "method" else "") + f"; got {value!r}")


def _label_of(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, str) else value
    return re.sub(r"[^A-Za-z0-9_.+-]+", "-", text).strip("-") or "v"


@dataclasses.dataclass(frozen=True)
class Condition:
    """An evaluation-only condition: overrides of eval.* and shape-preserving task.env.* settings."""

    name: str
    overrides: tuple[str, ...]
    where: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (axis, labels): applies only to matching cells

    def applies(self, cell: "Cell") -> bool:
        labels = dict(cell.coords)
        return all(labels.get(axis) in allowed for axis, allowed in self.where)

    @classmethod
    def parse(cls, name: str, value: Any) -> "Condition":
        """[overrides] or {"overrides": [...], "where": {axis: [labels]}}."""
        if isinstance(value, Mapping):
            unknown = sorted(set(value) - {"overrides", "where"})
            where = value.get("where", {})
            if unknown or not isinstance(where, Mapping):
                raise ValueError(f"eval condition {name!r} must be a list of overrides or {{'overrides': [...], "
                                 f"'where': {{axis: [labels]}}}}; got {dict(value)!r}")
            pairs = []
            for axis, labels in where.items():
                labels = [labels] if isinstance(labels, str) else labels
                if not isinstance(labels, Sequence) or not labels:
                    raise ValueError(f"eval condition {name!r}: where[{axis!r}] must be a non-empty list of labels")
                pairs.append((str(axis), tuple(str(v) for v in labels)))
            return cls(name, _check_overrides(f"eval condition {name!r}", value.get("overrides", [])), tuple(pairs))
        return cls(name, _check_overrides(f"eval condition {name!r}", value))

    def __post_init__(self):
        _check_label("eval condition", self.name)
        if self.name == "train":
            raise ValueError("eval condition 'train' is reserved for the evaluations made during training")
        from secd_jax import experiment

        for item in _check_overrides(f"eval condition {self.name!r}", self.overrides):
            key = item.split("=", 1)[0].strip().lstrip("-")
            if not key.startswith(experiment.EVAL_ONLY_PREFIXES):
                raise ValueError(f"eval condition {self.name!r}: {key!r} is not evaluation-only; a condition may set "
                                 f"only {' and '.join(p + '*' for p in experiment.EVAL_ONLY_PREFIXES)} (a trained "
                                 "setting needs a training axis)")


@dataclasses.dataclass(frozen=True)
class Cell:
    """One run: id (its folder name), task and method labels, its axis labels, the full override list
    (base, axes, grid-managed), the id of its teacher cell (distilled methods) and whether it runs only
    as a teacher (not a cell of the spec's product)."""

    id: str
    task: str
    method: str
    coords: tuple[tuple[str, str], ...]
    overrides: tuple[str, ...]
    run_dir: str
    teacher: str | None = None
    teacher_only: bool = False
    preset: str = ""  # the cell's own preset (an axis label's `preset=NAME`); empty: the spec's


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A grid: preset, base overrides, seeds, axes, eval conditions, output folder. Construction
    validates every cell's config (an unknown key raises ValueError naming the key and the cell)."""

    name: str
    preset: str = "quickstart"
    base: tuple[str, ...] = ()
    seeds: int = 1
    axes: tuple[Axis, ...] = ()
    eval: tuple[Condition, ...] = ()
    out_dir: str = ""
    notes: str = ""

    def __post_init__(self):
        from secd_jax import config as config_lib

        _check_label("grid name", self.name)
        object.__setattr__(self, "base", _check_overrides("base", self.base))
        if _preset_of(self.base):
            raise ValueError("base: 'preset=' belongs in the spec's 'preset' (or an axis label's overrides, for a "
                             "preset per cell)")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"seeds must be an integer >= 1; got {self.seeds!r}")
        names = [a.name for a in self.axes]
        if len(set(names)) != len(names):
            raise ValueError(f"axes repeat a name: {names}")
        conds = [c.name for c in self.eval]
        if len(set(conds)) != len(conds):
            raise ValueError(f"eval conditions repeat a name: {conds}")
        if "method" not in names:
            raise ValueError(f"grid {self.name!r} needs a 'method' axis (each cell names its method); methods: "
                             f"{', '.join(METHODS)}")
        if not self.out_dir:
            object.__setattr__(self, "out_dir", f"runs/grids/{self.name}")
        config_lib.preset(self.preset)  # an unknown preset raises here
        axes = {a.name: a for a in self.axes}
        for cond in self.eval:
            for axis, labels in cond.where:
                if axis not in axes:
                    raise ValueError(f"eval condition {cond.name!r}: where names axis {axis!r}; axes: {', '.join(axes)}")
                missing = [v for v in labels if v not in axes[axis].labels]
                if missing:
                    raise ValueError(f"eval condition {cond.name!r}: axis {axis!r} has no label(s) {missing}; labels: "
                                     f"{', '.join(axes[axis].labels)}")
        configs = {}
        cells = self.cells()
        for cell in cells:
            cfg = configs[cell.id] = cell_config(self, cell)
            if cfg.train.sweep:
                _check_cell_sweep(self, cell, cfg)
            if not cell.teacher_only:
                for cond in self.conditions(cell):
                    condition_config(self, cell, cond, cfg)
        for cell in cells:
            if cell.teacher and configs[cell.teacher].train.sweep:
                raise ValueError(f"grid {self.name!r} cell {cell.id!r} distils from cell {cell.teacher!r}, which is a "
                                 "sweep (train.sweep): a student needs ONE teacher model; sweep the teacher's method "
                                 "in a grid of its own, or give train.sweep to the student cells only (an axis label's "
                                 "overrides)")

    def conditions(self, cell: "Cell") -> tuple[Condition, ...]:
        """The eval conditions that apply to `cell` (none to a teacher-only cell)."""
        return () if cell.teacher_only else tuple(c for c in self.eval if c.applies(cell))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], default_name: str | None = None) -> "GridSpec":
        if not isinstance(d, Mapping):
            raise ValueError(f"a grid spec is a dict; got {type(d).__name__}")
        known = {"name", "preset", "base", "seeds", "axes", "eval", "out_dir", "notes"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"grid spec has unknown key(s) {unknown}; keys: {', '.join(sorted(known))}")
        axes = d.get("axes", {})
        evals = d.get("eval", {})
        if not isinstance(axes, Mapping) or not isinstance(evals, Mapping):
            raise ValueError("grid spec 'axes' and 'eval' must be dicts of name -> values")
        name = d.get("name", default_name)
        if not name:
            raise ValueError("grid spec needs a 'name'")
        return cls(name=str(name), preset=d.get("preset", "quickstart"), base=tuple(d.get("base", ())),
                   seeds=d.get("seeds", 1), axes=tuple(Axis.parse(k, v) for k, v in axes.items()),
                   eval=tuple(Condition.parse(k, v) for k, v in evals.items()),
                   out_dir=str(d.get("out_dir", "")), notes=str(d.get("notes", "")))

    def cells(self) -> list[Cell]:
        """The product of the axes in spec order, then the implicit teacher cells; teachers run first
        (`run_order`)."""
        from secd_jax.policies import registry

        combos: list[list[tuple[Axis, int]]] = [[]]
        for axis in self.axes:
            combos = [c + [(axis, i)] for c in combos for i in range(len(axis.labels))]
        out: dict[str, Cell] = {}
        implicit: dict[str, Cell] = {}
        for combo in combos:
            out_cell = self._cell(combo)
            out[out_cell.id] = out_cell
        for cid, cell in list(out.items()):
            need = registry.teacher_name(_family(cell.method))
            if need is None:
                continue
            siblings = [c for c in out.values() if _family(c.method) == need
                        and _without(c.coords, "method") == _without(cell.coords, "method")]
            if siblings:
                teacher = siblings[0]
            else:
                method = IMPLICIT_TEACHER[need]
                combo = [(a, i) for a, i in self._combo_of(cell)]
                teacher = self._cell(combo, method=method, teacher_only=True)
                implicit.setdefault(teacher.id, teacher)
            student_ov = cell.overrides + (f"teacher_checkpoint={pathlib.Path(teacher.run_dir) / 'best.npz'}",)
            out[cid] = dataclasses.replace(cell, teacher=teacher.id, overrides=student_ov)
        return list(out.values()) + list(implicit.values())

    def _combo_of(self, cell: Cell) -> list[tuple[Axis, int]]:
        labels = dict(cell.coords)
        return [(a, a.labels.index(labels[a.name])) for a in self.axes]

    def _cell(self, combo: list[tuple[Axis, int]], method: str | None = None, teacher_only: bool = False) -> Cell:
        from secd_jax import config as config_lib

        # an axis label may choose the cell's preset (`preset=NAME`, e.g. each task its own recipe); the
        # family switch of a method is left out when that preset already is the method's family
        presets = {axis.name: _preset_of(axis.overrides[i]) for axis, i in combo
                   if not (axis.name == "method" and method is not None) and _preset_of(axis.overrides[i])}
        if len(set(presets.values())) > 1:
            raise ValueError(f"grid {self.name!r}: axes {sorted(presets)} choose different presets "
                             f"{sorted(set(presets.values()))} for one cell")
        cell_preset = next(iter(presets.values()), "")
        preset_family = config_lib.preset(cell_preset or self.preset).policy_name

        def method_overrides(name):
            ov = METHODS.get(name) or TEACHER_METHODS[name]
            return ov[1:] if _family(name) == preset_family else ov

        # an implicit teacher trains one model per seed for its students to distil: never the base's sweep
        overrides = [o for o in self.base if not (teacher_only and o.split("=", 1)[0].strip() == "train.sweep")]
        coords = []
        for axis, i in combo:
            label = axis.labels[i]
            if axis.name == "method" and method is not None:
                label, extra = method, ()
            else:
                extra = tuple(o for o in axis.overrides[i] if not _preset_of((o,)))
            coords.append((axis.name, label))
            if axis.name == "method":
                overrides.extend(method_overrides(label))
            overrides.extend(extra)
        labels = dict(coords)
        cid = "__".join(label for _, label in coords) or "base"
        run_dir = str(pathlib.Path(self.out_dir) / cid)
        overrides += [f"train.seeds={self.seeds}", f"run.out_dir={run_dir}", "run.resume=true"]
        return Cell(cid, labels.get("task", ""), labels.get("method", ""), tuple(coords), tuple(overrides), run_dir,
                    teacher_only=teacher_only, preset=cell_preset)

    @property
    def results_path(self) -> pathlib.Path:
        return pathlib.Path("experiments") / "results" / f"{self.name}.json"


def _preset_of(overrides: Sequence[str]) -> str:
    """The preset an axis label's overrides choose (`preset=NAME`), else ''."""
    found = [item.partition("=")[2].strip() for item in overrides
             if item.partition("=")[0].strip().lstrip("-") == "preset"]
    if len(found) > 1:
        raise ValueError(f"overrides {list(overrides)} choose a preset {len(found)} times: one 'preset=' per label")
    return found[0] if found else ""


def _without(coords, name):
    return tuple((k, v) for k, v in coords if k != name)


def cell_config(spec: GridSpec, cell: Cell):
    """The cell's ExperimentConfig: preset + its overrides; a bad key raises ValueError naming the cell."""
    from secd_jax import config as config_lib

    try:
        cfg = config_lib.from_preset(cell.preset or spec.preset, cell.overrides)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"grid {spec.name!r} cell {cell.id!r}: {exc}") from None
    if _family(cell.method) != cfg.policy_name:
        raise ValueError(f"grid {spec.name!r} cell {cell.id!r}: method {cell.method!r} is a {_family(cell.method)!r} "
                         f"policy but the overrides select {cfg.policy_name!r}")
    if cfg.task.demos is None:  # cells of the same demonstration settings share one generated file
        task = config_lib.to_dict(cfg.task)
        key = {k: task[k] for k in ("name", "env", "num_demos", "demo_seed", "demo_noise", "demo_post_success")}
        for opt in ("demo_perturb", "demo_grasp_offset"):  # only when set, so older grids' files keep their names
            if task[opt]:
                key[opt] = task[opt]
        if task["demo_grasp_offset"]:
            key["demo_grasp_labels"] = task["demo_grasp_labels"]
        digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
        path = shared_demos_dir(spec) / f"{cfg.task.name}-{digest}" / "demos.hdf5"
        cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, demos=str(path)))
    if cell.teacher_only:
        # an implicit teacher is no table row: evaluated once, at its last step, its best.npz is its final
        # state. Its periodic evaluations (ten of 3 x 1000 episodes at 19 NFE for a 25000-step EDM) would
        # cost more GPU time than a student's whole training, and nobody reads them.
        last = -(-cfg.train.steps // cfg.train.steps_per_iter)
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, eval_every=last))
    return cfg


def _check_cell_sweep(spec: GridSpec, cell: Cell, cfg) -> None:
    """Refuse, when the spec loads, a train.sweep the cell's method cannot trace (e.g. a policy.* axis on
    a DP cell) or values its config refuses, rather than when that cell's turn comes."""
    from secd_jax import sweep as sweep_lib
    from secd_jax.policies import registry

    try:  # the check reads only the method's traced names and its config: any observation shape serves
        policy = registry.make_policy(cfg.policy_name, cfg.policy, {"state": (1,)}, 1)
        sweep_lib.check(sweep_lib.Sweep.parse(cfg.train.sweep), policy)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"grid {spec.name!r} cell {cell.id!r}: train.sweep: {exc}") from None


def condition_config(spec: GridSpec, cell: Cell, cond: Condition, cfg=None):
    """The cell's config under `cond`, checked without building env or policy: its keys, the env
    settings' values, a latency model that prices the cell's method, and the delay (converted from a
    latency) within the chunk (`experiment.check_eval_fits`). A problem raises ValueError naming both."""
    from secd_jax import config as config_lib, experiment

    cfg = cell_config(spec, cell) if cfg is None else cfg
    try:
        new = config_lib.apply_overrides(cfg, cond.overrides)
        experiment.check_eval_fits(new)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"grid {spec.name!r} cell {cell.id!r} eval condition {cond.name!r}: {exc}") from None
    return new


def shared_demos_dir(spec: GridSpec) -> pathlib.Path:
    return pathlib.Path(spec.out_dir) / "demos"


def load_spec(path: str | pathlib.Path) -> GridSpec:
    """A spec from a .json file or a .py file exposing a module-level dict `GRID`."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"grid spec {path} does not exist")
    if path.suffix == ".json":
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"grid spec {path} is not valid JSON: {exc}") from None
    elif path.suffix == ".py":
        module_spec = importlib.util.spec_from_file_location(f"_grid_spec_{path.stem}", path)
        module = importlib.util.module_from_spec(module_spec)
        module_spec.loader.exec_module(module)
        if not isinstance(getattr(module, "GRID", None), Mapping):
            raise ValueError(f"grid spec {path} defines no module-level dict GRID")
        d = module.GRID
    else:
        raise ValueError(f"grid spec {path} must be a .json or .py file")
    return GridSpec.from_dict(d, default_name=path.stem)


def run_order(cells: Sequence[Cell]) -> list[Cell]:
    """Teachers first (a student needs its teacher's best.npz), otherwise in spec order."""
    teachers = {c.teacher for c in cells if c.teacher}
    return sorted(cells, key=lambda c: (0 if c.id in teachers else 1))


# ------------------------------------------------------------------------------------------- state


def _results(run_dir: pathlib.Path) -> dict | None:
    path = run_dir / "results.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def condition_path(cell: Cell, cond: Condition) -> pathlib.Path:
    return pathlib.Path(cell.run_dir) / f"eval_{cond.name}.json"


def _condition_done(cell: Cell, cond: Condition) -> bool:
    path = condition_path(cell, cond)
    if not path.exists():
        return False
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError:
        return False
    best = pathlib.Path(cell.run_dir) / "best.json"
    step = json.loads(best.read_text()).get("step") if best.exists() else None
    if not (doc.get("overrides") == list(cond.overrides) and (step is None or doc.get("step") == step)):
        return False
    # a swept cell's per-value bests: each must still be the step the condition evaluated
    files = [f for f in doc.get("checkpoints", []) if f != "best.npz"]
    if files:
        seeds = len(doc["steps_per_member"]) // len(files)
        for i, name in enumerate(files):
            meta = (pathlib.Path(cell.run_dir) / name).with_suffix(".json")
            if not meta.exists() or json.loads(meta.read_text()).get("step") != doc["steps_per_member"][i * seeds]:
                return False
    return True


def cell_state(spec: GridSpec, cell: Cell) -> dict[str, Any]:
    """{'state': 'done' | 'evaluating' | 'partial' | 'pending' | 'broken', 'step', 'steps', 'conditions':
    {name: bool}} (+ 'problem' when broken): done = results.json holds the full step count and every
    eval condition is written; broken = an unfinished run directory with no readable checkpoint (its
    files were copied without the .npz, or lost), which cannot resume."""
    from secd_jax import checkpoint

    steps = cell_config(spec, cell).train.steps
    run_dir = pathlib.Path(cell.run_dir)
    res = _results(run_dir)
    trained = res is not None and int(res.get("steps", -1)) >= steps
    conditions = {c.name: trained and _condition_done(cell, c) for c in spec.conditions(cell)}
    step = int(res["steps"]) if trained else 0
    if not trained and run_dir.is_dir():
        try:
            latest = checkpoint.latest(run_dir)
        except ValueError as exc:
            return {"state": "broken", "step": 0, "steps": steps, "conditions": conditions,
                    "problem": f"{exc}; remove {run_dir} to train the cell afresh"}
        step = int(re.sub(r"\D", "", latest.stem) or 0) if latest is not None else 0
    if trained:
        state = "done" if all(conditions.values()) else "evaluating"
    else:
        state = "partial" if step else "pending"
    return {"state": state, "step": step, "steps": steps, "conditions": conditions}


# --------------------------------------------------------------------------------------------- run


def _log(msg: str) -> None:
    from secd_jax import experiment

    experiment.log(msg)


def _ensure_shared_demos(spec: GridSpec, cfg) -> None:
    """Generate the grid's shared demonstrations file of `cfg`'s task settings once (`cell_config`)."""
    from secd_jax import experiment

    path = pathlib.Path(cfg.task.demos)
    if path.exists() or path.parent.parent != shared_demos_dir(spec):
        return
    plain = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, demos=None))
    path.parent.mkdir(parents=True, exist_ok=True)
    # Cells run side by side (--placement per-device) may need the same file: the first generates it
    # under the lock, the others wait and then find it (the file is written whole, then renamed).
    with open(path.parent / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.exists():
            experiment.ensure_demos(plain, experiment.make_env(plain), path.parent)


def _device() -> dict[str, str]:
    import jax

    d = jax.devices()[0]
    return {"device": str(getattr(d, "device_kind", d)), "platform": d.platform}


def condition_checkpoint(cell: Cell) -> tuple[dict, dict, list[int], list[str]]:
    """(arrays, metadata, step of each member, files) of what a cell's conditions evaluate: best.npz; for
    a swept cell each value's own best (`best_value_<i>.npz`, `progress.Checkpointer`) stacked back in
    member order under the run's config, so that every value is judged at ITS best step, as its unswept
    cell would be (best.npz is the best mean over all values)."""
    import numpy as np

    from secd_jax import checkpoint, config as config_lib

    run = pathlib.Path(cell.run_dir)
    arrays, meta = checkpoint.load(run / "best.npz")
    cfg = config_lib.from_dict(meta["config"])
    if not cfg.train.sweep:
        return arrays, meta, [int(meta["step"])] * cfg.train.members, ["best.npz"]
    from secd_jax import sweep as sweep_lib

    n_values = sweep_lib.Sweep.parse(cfg.train.sweep).num_values
    files = [run / f"best_value_{i}.npz" for i in range(n_values)]
    missing = [f.name for f in files if not f.exists()]
    if missing:  # a run from before per-value bests: every value at the shared best step
        _log(f"{cell.id}: no {missing[0]}...; its conditions evaluate best.npz (the best mean over all values)")
        return arrays, meta, [int(meta["step"])] * cfg.train.members, ["best.npz"]
    parts = [checkpoint.load(f) for f in files]
    stacked = dict(arrays)
    for k in arrays:
        if k.startswith("state/"):
            stacked[k] = np.concatenate([a[k] for a, _ in parts], axis=0)
    steps = [int(m["step"]) for _, m in parts for _ in range(cfg.train.seeds)]
    return stacked, meta, steps, [f.name for f in files]


def evaluate_condition(cell: Cell, cond: Condition) -> dict[str, Any]:
    """Every seed of the cell's best checkpoint (`condition_checkpoint`) under `cond`, in one compiled
    program -> eval_<name>.json."""
    import jax

    from secd_jax import _io, config as config_lib, evaluate, experiment

    arrays, meta, steps, files = condition_checkpoint(cell)
    path = pathlib.Path(cell.run_dir) / files[0]
    cfg = experiment.eval_config(config_lib.from_dict(meta["config"]), cond.overrides)
    prep, params = experiment.trained_policies(cfg, arrays, where=str(path))
    seeds_rollout = evaluate.over_seeds(evaluate.make_rollout(prep.env, prep.planner, cfg.eval))
    per_seed = experiment.evaluate_seeds(prep, seeds_rollout, params, evaluate.episode_keys(cfg.eval))
    doc = {"condition": cond.name, "overrides": list(cond.overrides), "checkpoint": str(path), "step": int(meta["step"]),
           "checkpoints": files, "steps_per_member": steps,
           "eval": config_lib.to_dict(cfg.eval), "env": config_lib.to_dict(cfg.task.env), **seeds_rollout.delay,
           "per_seed": per_seed, **_device(), "jax_device": str(jax.devices()[0])}
    _io.atomic_write_text(condition_path(cell, cond), json.dumps(doc, indent=1, default=float) + "\n")
    return doc


def _selection(spec: GridSpec, only: Sequence[str], max_cells: int | None) -> tuple[dict[str, Cell], list[Cell]]:
    """({id: cell} of the spec, the cells to consider in run order): `only`'s cells and their teachers."""
    cells = {c.id: c for c in spec.cells()}
    if only:
        unknown = [c for c in only if c not in cells]
        if unknown:
            raise ValueError(f"--only names unknown cell(s) {unknown}; cells: {', '.join(cells)}")
        chosen = set(only) | {cells[c].teacher for c in only if cells[c].teacher}
        selected = [c for c in cells.values() if c.id in chosen]
    else:
        selected = list(cells.values())
    if max_cells is not None and max_cells < 1:
        raise ValueError(f"--max-cells must be >= 1; got {max_cells}")
    return cells, run_order(selected)


def run(spec: GridSpec, *, only: Sequence[str] = (), max_cells: int | None = None, runner=None,
        placement: str = "sequential", keep_checkpoints: str = "last") -> list[str]:
    """Run the grid's unfinished cells (teachers first), one at a time; returns the ids that did work.

    only: cell ids to run (their teachers are added); max_cells: stop after this many cells did work
    (finished cells that are skipped do not count). runner: `experiment.run` (a test may wrap it).
    placement: 'sequential' (each cell on `train.devices` as its config says, 1 by default) or 'shard'
    (each cell data-parallel over every device, `train.devices=auto`; see secd_jax.parallel).
    keep_checkpoints: what a finished cell keeps on disk (`prune_checkpoints`).
    """
    from secd_jax import _io, experiment, progress
    from experiments.results import git_commit

    runner = runner or experiment.run
    _check_keep(keep_checkpoints)
    if placement not in ("sequential", "shard"):
        raise ValueError(f"placement {placement!r} is not run in this process: 'sequential' or 'shard' here, "
                         "'per-device' through run_per_device")
    cells, order = _selection(spec, only, max_cells)
    worked: list[str] = []
    for n, cell in enumerate(order, 1):
        st = cell_state(spec, cell)
        head = f"grid {spec.name}: cell {n}/{len(order)} {cell.id}"
        if st["state"] == "done":
            _log(f"{head}: done ({st['steps']} steps), skipped")
            continue
        if max_cells is not None and len(worked) >= max_cells:
            _log(f"{head}: {st['state']}; stopping after --max-cells {max_cells}")
            break
        if st["state"] == "broken":
            raise ValueError(f"{head}: {st['problem']}")
        worked.append(cell.id)
        if st["state"] in ("pending", "partial"):
            if cell.teacher:
                teacher = cells[cell.teacher]
                if cell_state(spec, teacher)["state"] not in ("done", "evaluating"):
                    raise ValueError(f"{head}: its teacher {teacher.id} has not finished (run it first)")
            _log(f"{head}: training" + (f", resuming from step {st['step']}" if st["state"] == "partial" else "")
                 + (f" (teacher {cell.teacher})" if cell.teacher else "") + f", {st['steps']} steps x {spec.seeds} seed(s)")
            cfg = cell_config(spec, cell)
            if placement == "shard":
                cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, devices="auto"))
            _ensure_shared_demos(spec, cfg)
            record = {"grid": spec.name, "cell": cell.id, "task": cell.task, "method": cell.method,
                      "preset": cell.preset or spec.preset,
                      "coords": dict(cell.coords), "overrides": list(cell.overrides), "teacher": cell.teacher,
                      "teacher_only": cell.teacher_only, "commit": git_commit(), **_device()}
            stopped = None
            try:
                runner(cfg)
            except progress.Interrupted as exc:
                if not exc.finished:
                    raise
                stopped = exc  # stopped in its last iteration: trained, its conditions wait for the next run
            _io.atomic_write_text(pathlib.Path(cell.run_dir) / "grid.json", json.dumps(record, indent=1) + "\n")
            if stopped is not None:
                raise stopped
        for cond in spec.conditions(cell):
            if _condition_done(cell, cond):
                continue
            _log(f"{head}: evaluating condition {cond.name} {list(cond.overrides)} over best.npz, {spec.seeds} seed(s)")
            doc = evaluate_condition(cell, cond)
            _log(f"{head}: {cond.name}: success per seed {[r['success_rate'] for r in doc['per_seed']]}"
                 f" ({latency.describe(doc)})")
        freed = prune_checkpoints(cell, keep_checkpoints)
        if freed:
            _log(f"{head}: done; removed {freed / 1e9:.1f} GB of checkpoints (--keep-checkpoints {keep_checkpoints})")
    return worked


KEEP_CHECKPOINTS = ("all", "last", "best")


def _check_keep(keep: str) -> None:
    if keep not in KEEP_CHECKPOINTS:
        raise ValueError(f"--keep-checkpoints must be one of {KEEP_CHECKPOINTS}; got {keep!r}")


def prune_checkpoints(cell: Cell, keep: str) -> int:
    """A finished cell's checkpoint files beyond what `keep` asks; returns the bytes freed.

    all: every file the run kept (`run.keep_last`); last: best.npz (its conditions and students read
    it) and the newest checkpoint (a longer run of the same cell resumes from it); best: best.npz only
    (the cell can then be evaluated, not extended). A full-size 3-seed checkpoint is ~3 GB: a grid that
    keeps every file of every cell outgrows a 64 GB disk within a dozen cells. The checkpoints' .json
    metadata stays, and so does each best_value_<i>.npz of a swept cell."""
    _check_keep(keep)
    run_dir = pathlib.Path(cell.run_dir)
    ckpts = sorted(run_dir.glob("ckpt_*.npz"))
    doomed = [] if keep == "all" else ckpts[:-1] if keep == "last" else ckpts
    freed = 0
    for path in doomed:
        st = path.stat()
        freed += st.st_size if st.st_nlink == 1 else 0  # a hard link to best.npz frees nothing
        path.unlink()
    if keep == "best" and doomed:
        (run_dir / "last.json").unlink(missing_ok=True)  # it named a checkpoint that is gone
    return freed


# ------------------------------------------------------------------------- cells side by side

PLACEMENTS = ("sequential", "per-device", "shard")
_ROOT = pathlib.Path(__file__).resolve().parents[1]  # the folder holding experiments/ and secd_jax/


def local_devices() -> tuple[str, int]:
    """(platform, count) of this machine's JAX devices, asked of a child process: the parent of the
    per-device workers must not start JAX itself (on a GPU it would reserve most of every card's memory
    for a process that trains nothing)."""
    code = "import json, jax; d = jax.local_devices(); print(json.dumps([d[0].platform, len(d)]))"
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"could not list this machine's JAX devices: {out.stderr.strip()[-2000:]}")
    platform, count = json.loads(out.stdout.strip().splitlines()[-1])
    return str(platform), int(count)


STOP_GRACE_S = 180.0  # a stopped worker's time to finish its iteration (an evaluation, maybe) and checkpoint
GPU_MEMORY_SHARE = 0.9  # of a card's memory, split between the workers that share it (slot_env per_card)


def slot_env(platform: str, slot: int, base: Mapping[str, str] | None = None,
             per_card: int = 1, cards: int | None = None) -> dict[str, str]:
    """The environment of the worker on slot `slot`, which sees one device alone.

    cuda/gpu: CUDA_VISIBLE_DEVICES is the (slot % cards)-th of the parent's visible cards (all cards
    when unset; cards=None: the slot-th), so that workers spread over the cards before any card gets a
    second. With per_card = N > 1, up to N workers share a card, and each may take
    GPU_MEMORY_SHARE / N of its memory (XLA_PYTHON_CLIENT_MEM_FRACTION, unless the parent set one):
    JAX's default preallocation of 75% would leave the second worker out of memory.
    cpu: one host device (a forced --xla_force_host_platform_device_count is dropped), the workers share
    the cores. SECD_GRID_SLOT names the slot in the worker's log."""
    env = dict(os.environ if base is None else base)
    if platform in ("gpu", "cuda"):
        card = slot % cards if cards else slot
        visible = [v.strip() for v in env.get("CUDA_VISIBLE_DEVICES", "").split(",") if v.strip()]
        if visible and card >= len(visible):
            raise ValueError(f"device slot {slot} (card {card}) is not among "
                             f"CUDA_VISIBLE_DEVICES={env['CUDA_VISIBLE_DEVICES']}")
        env["CUDA_VISIBLE_DEVICES"] = visible[card] if visible else str(card)
        if per_card > 1 and "XLA_PYTHON_CLIENT_MEM_FRACTION" not in env:
            env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{GPU_MEMORY_SHARE / per_card:.3f}"
    elif platform == "cpu":
        flags = re.sub(r"--xla_force_host_platform_device_count=\d+", "", env.get("XLA_FLAGS", ""))
        env["XLA_FLAGS"] = " ".join(flags.split())
        env["JAX_PLATFORMS"] = "cpu"
    else:
        raise ValueError(f"--placement per-device knows how to give a worker one cpu or cuda device; this "
                         f"machine's devices are {platform!r} (use --placement shard or sequential)")
    env["SECD_GRID_SLOT"] = str(slot)
    env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def _launch_worker(spec_path: str, cell: Cell, env: Mapping[str, str], log_path: pathlib.Path,
                   keep_checkpoints: str = "last") -> subprocess.Popen:
    """`secd grid run SPEC --only CELL` in a child process, its output appended to log_path."""
    with open(log_path, "ab") as log:
        return subprocess.Popen([sys.executable, "-m", "experiments.grid", "run", str(spec_path), "--only", cell.id,
                                 "--keep-checkpoints", keep_checkpoints],
                                env=dict(env), stdout=log, stderr=subprocess.STDOUT)


def _tail(path: pathlib.Path, lines: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").replace("\r", "\n").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def run_per_device(spec_path: str | pathlib.Path, *, only: Sequence[str] = (), max_cells: int | None = None,
                   workers: int | None = None, devices: tuple[str, int] | None = None, launch=None,
                   poll_s: float = 2.0, cells_per_device: int = 1,
                   keep_checkpoints: str = "last") -> tuple[list[str], dict[str, str]]:
    """Run the grid's unfinished cells side by side, one worker process per local device, each seeing
    only its own device (`slot_env`); returns (ids that finished, {id: why} of those that failed).

    A cell starts when a device is free and its teacher (distilled methods) has finished; a student
    of a failed teacher is not started. A failed cell does not stop the others: its log's last lines are
    printed and the rest of the grid runs. Every worker is `secd grid run SPEC --only CELL` (resumable),
    so an interrupted grid continues where it stopped with either placement. Logs:
    `<out_dir>/logs/<cell>.log`.

    workers: parallel cells (default: local devices x cells_per_device; on the CPU any number, sharing
    the cores); cells_per_device: GPU cells that share one card (slot_env splits its memory), for cells
    too small to keep a card busy alone: one cell's compiling, host work and checkpoint writing leave
    the card idle, and another cell's kernels fill it. Workers share a persistent compilation cache,
    `<out_dir>/.xla_cache` (JAX_COMPILATION_CACHE_DIR, unless set); devices: (platform, count) instead of asking JAX
    (`local_devices`); launch(cell, env, log_path) -> Popen-like with poll/terminate/wait (a test may
    replace the worker).
    """
    spec = load_spec(spec_path)
    _, order = _selection(spec, only, max_cells)
    platform, count = devices or local_devices()
    if isinstance(cells_per_device, bool) or not isinstance(cells_per_device, int) or cells_per_device < 1:
        raise ValueError(f"--cells-per-device must be an integer >= 1; got {cells_per_device!r}")
    slot_env(platform, 0, {})  # refuses a platform it cannot split before anything starts
    slots = count * cells_per_device if workers is None else workers
    if isinstance(slots, bool) or not isinstance(slots, int) or slots < 1:
        raise ValueError(f"--workers must be an integer >= 1; got {slots!r}")
    if platform != "cpu" and slots > count * cells_per_device:
        raise ValueError(f"--workers {slots} exceeds this machine's {count} {platform} device(s) x "
                         f"--cells-per-device {cells_per_device}")
    # slots go round the cards (slot % count); a card then holds ceil(slots / count) workers at most,
    # and each of them gets that share of its memory (fewer workers than cards x N: a larger share)
    share = -(-slots // count) if platform != "cpu" else 1
    _check_keep(keep_checkpoints)
    launch = launch or (lambda cell, env, log_path: _launch_worker(str(spec_path), cell, env, log_path, keep_checkpoints))
    waiting: list[Cell] = []
    failed: dict[str, str] = {}
    for cell in order:
        st = cell_state(spec, cell)
        if st["state"] == "done":
            _log(f"grid {spec.name}: {cell.id}: done, skipped")
        elif st["state"] == "broken":
            failed[cell.id] = st["problem"]
            _log(f"grid {spec.name}: {cell.id} not started: {st['problem']}")
        else:
            waiting.append(cell)
    if max_cells is not None:
        waiting = waiting[:max_cells]
    log_dir = pathlib.Path(spec.out_dir) / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    # one persistent XLA cache for the workers (unless the caller set one): a cell resumed in the next
    # 10-minute call, and cells of one method and task, compile their programs once
    compile_cache = pathlib.Path(spec.out_dir).resolve() / ".xla_cache"
    _log(f"grid {spec.name}: {len(waiting)} cell(s) to run on {slots} {platform} worker(s)")
    free, running = list(range(slots)), {}
    finished: list[str] = []
    # SIGTERM (a plain `timeout`, `kill`) stops the parent as Ctrl-C does, so that it passes the stop
    # on to its workers and waits for their checkpoints instead of dying and orphaning them
    main_thread = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main_thread else {}
    if previous and previous[signal.SIGTERM] is not signal.SIG_IGN:
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        while waiting or running:
            for slot, (cell, proc, t0, log_path) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                del running[slot]
                free.append(slot)
                if rc == 0:
                    finished.append(cell.id)
                    _log(f"grid {spec.name}: {cell.id} finished on slot {slot} in {time.monotonic() - t0:.0f} s")
                else:
                    failed[cell.id] = f"exit status {rc}, log {log_path}"
                    _log(f"grid {spec.name}: {cell.id} FAILED on slot {slot} (exit status {rc}); the end of "
                         f"{log_path}:\n{_tail(log_path)}")
            for cell in list(waiting):
                if cell.teacher in failed:
                    waiting.remove(cell)
                    failed[cell.id] = f"its teacher {cell.teacher} failed"
                    _log(f"grid {spec.name}: {cell.id} not started: its teacher {cell.teacher} failed")
            busy = {c.id for c in waiting} | {c.id for c, *_ in running.values()}
            for cell in list(waiting):
                if not free:
                    break
                if cell.teacher in busy:
                    continue
                slot = min(free)
                free.remove(slot)
                waiting.remove(cell)
                log_path = log_dir / f"{cell.id}.log"
                env = slot_env(platform, slot, per_card=share, cards=count)
                env.setdefault("JAX_COMPILATION_CACHE_DIR", str(compile_cache))
                running[slot] = (cell, launch(cell, env, log_path),
                                 time.monotonic(), log_path)
                _log(f"grid {spec.name}: {cell.id} started on slot {slot} ({platform}), log {log_path}")
            if waiting and not running:
                raise RuntimeError(f"grid {spec.name}: cells {[c.id for c in waiting]} wait for teachers that never run")
            if running:
                time.sleep(poll_s)
    except BaseException:
        if main_thread:  # the same stop arriving again (a process group's SIGINT, then SIGTERM) must not
            for sig in (signal.SIGINT, signal.SIGTERM):  # cut the shutdown short
                signal.signal(sig, signal.SIG_IGN)
        if running:
            _log(f"grid {spec.name}: stopping {[c.id for c, *_ in running.values()]}: each checkpoints the "
                 f"iteration in flight and exits (up to {STOP_GRACE_S:.0f} s); the next run resumes them")
        for cell, proc, _, _ in running.values():
            proc.terminate()  # SIGTERM: the worker's StopOnSignal checkpoints, and the cell resumes from there
        deadline = time.monotonic() + STOP_GRACE_S  # one grace for all workers, not one each
        for cell, proc, _, _ in running.values():
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
    return finished, failed


# ------------------------------------------------------------------------------------------ status


def status_lines(spec: GridSpec) -> list[str]:
    lines = [f"grid {spec.name}: preset {spec.preset}, {spec.seeds} seed(s), out_dir {spec.out_dir}"]
    cells = run_order(spec.cells())
    counts: dict[str, int] = {}
    for cell in cells:
        st = cell_state(spec, cell)
        counts[st["state"]] = counts.get(st["state"], 0) + 1
        conds = ", ".join(f"{k} {'done' if v else 'pending'}" for k, v in st["conditions"].items())
        lines.append(f"  {cell.id:<40} {st['state']:<10} step {st['step']}/{st['steps']}"
                     + (f"  teacher {cell.teacher}" if cell.teacher else "")
                     + ("  (teacher only)" if cell.teacher_only else "") + (f"  preset {cell.preset}" if cell.preset else "")
                     + (f"  eval: {conds}" if conds else "") + (f"\n      {st['problem']}" if "problem" in st else ""))
    lines.append("  " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    return lines


# ------------------------------------------------------------------------------------------ report


def _mean_std(vals: Sequence[float]) -> tuple[float, float]:
    vals = np.asarray(vals, float)
    return float(vals.mean()), float(vals.std(ddof=1)) if len(vals) > 1 else 0.0


def _value_text(v: Any) -> str:
    """A swept value in a row label: a number as written, a tuple value (SECD's temperatures) in
    parentheses, so that fields stay apart ('temperatures=(0.02, 0.05); lambda_clock=0.1')."""
    return "(" + ", ".join(str(x) for x in v) + ")" if isinstance(v, (list, tuple)) else str(v)


def report_cells(spec: GridSpec) -> list[dict[str, Any]]:
    """Results-schema cells (experiments.results) of every finished reported cell: its training
    evaluations (condition 'train') and one cell per evaluated condition, each with a 'grid' entry
    (cell id, axis labels, condition), 'nfe' and the pooled Wilson interval of its episodes."""
    from secd_jax import stats

    out = []
    for cell in spec.cells():
        if cell.teacher_only:
            continue
        st = cell_state(spec, cell)
        if st["state"] not in ("done", "evaluating"):
            continue
        run_dir = pathlib.Path(cell.run_dir)
        res = _results(run_dir)
        task = cell.task or res["task"]
        # a swept cell (train.sweep among its overrides) reports one row per value combination
        groups = results_lib.sweep_groups(json.loads((run_dir / "config.json").read_text()))
        for (values, members), base in zip(groups, results_lib.cells_from_run(run_dir, task=task, method=cell.method)):
            label = cell.id + ("" if not values else "[" + "; ".join(
                f"{k.split('.', 1)[1]}={_value_text(v)}" for k, v in values.items()) + "]")
            episodes = base["episodes"]
            best = [p["best"] for p in base["per_seed"]]
            rate, ci = stats.pooled_interval([round(b * episodes) for b in best], [episodes] * len(best))
            base.update(nfe=res["nfe"], pooled_best=rate, pooled_best_ci95=list(ci),
                        final_five_mean=_mean_std([p["final_five_mean"] for p in base["per_seed"]])[0],
                        final_five_std=_mean_std([p["final_five_mean"] for p in base["per_seed"]])[1],
                        grid={"cell": label, "coords": dict(cell.coords), "condition": "train",
                              **({"cell_id": cell.id, "sweep_values": values} if values else {})})
            out.append(base)
            out.extend(_condition_cells(spec, cell, st, task, res, label, values, members))
    return out


def _member_checkpoint(doc: Mapping[str, Any], member: int, seeds: int) -> str:
    """The file a condition evaluated member `member` from: best.npz, or its value's best_value_<i>.npz."""
    files = doc.get("checkpoints", ["best.npz"])
    return files[0] if len(files) == 1 else files[member // seeds]


def _condition_cells(spec, cell, st, task, res, label, values, members) -> list[dict[str, Any]]:
    """The cells of `cell`'s evaluated conditions over best.npz, for its `members` (a sweep's value
    combination `values`, or every seed)."""
    from secd_jax import stats

    out = []
    for cond in spec.conditions(cell):
        if not st["conditions"].get(cond.name):
            continue
        doc = json.loads(condition_path(cell, cond).read_text())
        per = [doc["per_seed"][m] for m in members]
        steps = [int(doc.get("steps_per_member", [doc["step"]] * len(doc["per_seed"]))[m]) for m in members]
        rates = [r["success_rate"] for r in per]
        rate, ci = stats.pooled_interval([r["successes"] for r in per], [r["episodes"] for r in per])
        mean, std = _mean_std(rates)
        ev = {k: doc["eval"][k] for k in ("n_execute", "inference_delay", "episode_length", "seed")}
        ev["inference_delay"] = doc.get("inference_delay", ev["inference_delay"])  # converted from a latency
        if doc.get("latency"):
            ev["latency"] = doc["latency"]
        cups = {}
        if all("cups_active" in r for r in per):  # the conveyor: per-cup success pooled over seeds
            c_rate, c_ci = stats.pooled_interval([r["cups_delivered"] for r in per], [r["cups_active"] for r in per])
            cups = {"cups_delivered_pooled": c_rate, "cups_delivered_ci95": list(c_ci)}
            if all("pair_successes" in r for r in per):  # pair-level success: both cups of a pair retrieved
                p_rate, p_ci = stats.pooled_interval([r["pair_successes"] for r in per],
                                                     [r["pair_episodes"] for r in per])
                cups.update(pair_success_pooled=p_rate, pair_success_ci95=list(p_ci))
        out.append({
            **cups,
            "task": task, "method": cell.method, "seeds": len(per), "episodes": int(per[0]["episodes"]),
            "steps": max(steps),
            "per_seed": [{"best": r["success_rate"], "best_step": st, "best_ci95": r["success_ci95"],
                          "final_five_mean": r["success_rate"], "curve": [[st, r["success_rate"]]],
                          **({"best_clock_profile": r["clock_profile"]} if "clock_profile" in r else {})}
                         for r, st in zip(per, steps)],
            "best_mean": mean, "best_std": std, "final_five_mean": mean, "final_five_std": std,
            "eval": {**ev, "condition": cond.name, "overrides": list(cond.overrides), "env": doc["env"]},
            "nfe": res["nfe"], "pooled_best": rate, "pooled_best_ci95": list(ci),
            "grid": {"cell": label, "coords": dict(cell.coords), "condition": cond.name,
                     "checkpoint": _member_checkpoint(doc, members[0], len(per)),
                     **({"cell_id": cell.id, "sweep_values": values} if values else {})},
            **({"sweep_values": values} if values else {}),
        })
    return out


COLUMNS = ("cell", "task", "method", "condition", "nfe", "delay", "latency_ms", "seeds", "episodes", "steps", "best_mean",
           "best_std", "pooled_best", "pooled_ci95_low", "pooled_ci95_high", "final_five_mean", "final_five_std",
           "cups_delivered", "cups_ci95_low", "cups_ci95_high")


def table_rows(cells: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    return [{"cell": c["grid"]["cell"], "task": c["task"], "method": c["method"], "condition": c["grid"]["condition"],
             "nfe": c["nfe"], "seeds": c["seeds"], "episodes": c["episodes"], "steps": c["steps"],
             "best_mean": c["best_mean"], "best_std": c["best_std"], "pooled_best": c["pooled_best"],
             "pooled_ci95_low": c["pooled_best_ci95"][0], "pooled_ci95_high": c["pooled_best_ci95"][1],
             "final_five_mean": c["final_five_mean"], "final_five_std": c["final_five_std"],
             "delay": c.get("eval", {}).get("inference_delay", ""),
             "latency_ms": (c.get("eval", {}).get("latency") or {}).get("latency_ms", ""),
             "cups_delivered": c.get("cups_delivered_pooled", ""),
             "cups_ci95_low": (c.get("cups_delivered_ci95") or ["", ""])[0],
             "cups_ci95_high": (c.get("cups_delivered_ci95") or ["", ""])[1]} for c in cells]


def markdown(rows: Sequence[Mapping[str, Any]], title: str) -> str:
    lines = [f"### {title}", "",
             "Success: per seed the best evaluation (training) or the one evaluation of best.npz (a condition); "
             "mean +- std across seeds; pooled = every seed's episodes as one sample, with its 95% Wilson interval. "
             "Delay: the inference delay in control steps (with the latency it was converted from). Per cup: the "
             "conveyor's delivered share of active cups, pooled over seeds (Wilson, cups counted as independent).",
             "", "| cell | task | method | condition | NFE | delay | seeds x episodes | steps | success mean +- std | "
             "pooled [95% CI] | final-5 mean +- std | per cup [95% CI] |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        delay = f"{r['delay']}" + (f" ({r['latency_ms']:g} ms)" if r["latency_ms"] != "" else "")
        cups = (f"{r['cups_delivered']:.3f} [{r['cups_ci95_low']:.3f}, {r['cups_ci95_high']:.3f}]"
                if r["cups_delivered"] != "" else "")
        lines.append(f"| {r['cell']} | {r['task']} | {r['method']} | {r['condition']} | {r['nfe']} | {delay} | "
                     f"{r['seeds']} x {r['episodes']} | {r['steps']} | {r['best_mean']:.3f} +- {r['best_std']:.3f} | "
                     f"{r['pooled_best']:.3f} [{r['pooled_ci95_low']:.3f}, {r['pooled_ci95_high']:.3f}] | "
                     f"{r['final_five_mean']:.3f} +- {r['final_five_std']:.3f} | {cups} |")
    return "\n".join(lines) + "\n"


def to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def success_plot(cells: Sequence[Mapping[str, Any]], out_png: pathlib.Path) -> str | None:
    """One panel per task: a bar per (method, condition) cell at its across-seed mean, the pooled 95%
    Wilson interval as the error bar, each seed as a dot."""
    if not cells:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(c["task"] for c in cells))
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(4.0, 1.0 + 0.8 * len(cells)), 3.6), dpi=120, squeeze=False)
    for ax, task in zip(axes[0], tasks):
        mine = [c for c in cells if c["task"] == task]
        x = np.arange(len(mine))
        means = np.array([c["best_mean"] for c in mine])
        lo = means - np.array([c["pooled_best_ci95"][0] for c in mine])
        hi = np.array([c["pooled_best_ci95"][1] for c in mine]) - means
        ax.bar(x, means, color="#8fb3d9", yerr=np.clip([lo, hi], 0, None), capsize=3)
        for i, c in enumerate(mine):
            ax.plot([i] * c["seeds"], [p["best"] for p in c["per_seed"]], "k.", ms=4)
        labels = [c["method"] + ("" if c["grid"]["condition"] == "train" else f"\n{c['grid']['condition']}") for c in mine]
        other = [c["grid"]["cell"] for c in mine]
        if len(set(labels)) < len(labels):  # several cells per method: name them by cell id
            labels = other
        ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=7)
        ax.set_ylim(0, 1.02)
        ax.set_title(task, fontsize=9)
        ax.set_ylabel("success (mean over seeds; pooled 95% CI)", fontsize=7)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return str(out_png)


def clock_plot(cells: Sequence[Mapping[str, Any]], out_png: pathlib.Path) -> str | None:
    """SECD's execution clock phi(u), one panel per task: for each cell whose policy has a clock, the
    median clock over the chunks of its best evaluation (`stats.clock_profile`), averaged over seeds,
    with the seeds' mean 10-90% band; the uniform clock (variant B, a fixed rate) dashed. None when no
    cell has a clock profile (no SECD C/D cell, or cells evaluated before profiles were recorded)."""
    withclock = [c for c in cells if c["per_seed"] and all("best_clock_profile" in p for p in c["per_seed"])]
    if not withclock:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(c["task"] for c in withclock))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.8), dpi=120, squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax, task in zip(axes[0], tasks):
        mine = [c for c in withclock if c["task"] == task]
        for i, c in enumerate(mine):
            prof = [p["best_clock_profile"] for p in c["per_seed"]]
            med, lo, hi = (np.mean([q[k] for q in prof], axis=0) for k in ("median", "q10", "q90"))
            u = np.linspace(0, 1, len(med))
            cond = c["grid"]["condition"]
            label = c["grid"]["cell"] + ("" if cond == "train" else f" ({cond})")
            ax.plot(u, med, color=colours(i % 10), lw=1.5, label=f"{label}, {sum(q['chunks'] for q in prof)} chunks")
            ax.fill_between(u, lo, hi, color=colours(i % 10), alpha=0.15, lw=0)
        ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="uniform clock")
        ax.set_xlabel("u = h / (H - 1)", fontsize=8)
        ax.set_ylabel("phi(u): median over chunks, 10-90% band", fontsize=8)
        ax.set_title(f"{task}: execution clock at the best evaluation", fontsize=9)
        ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return str(out_png)


def report(spec: GridSpec, *, out_dir: str | pathlib.Path | None = None, results_path: str | pathlib.Path | None = None,
           device: str | None = None) -> dict[str, Any]:
    """Tables (markdown, CSV), plots and the results file of the finished cells; returns the paths and the
    results document."""
    from secd_jax import _io, diagnose
    from experiments.results import git_commit

    out = pathlib.Path(out_dir) if out_dir else pathlib.Path(spec.out_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    cells = report_cells(spec)
    if not cells:
        raise ValueError(f"grid {spec.name}: no cell has finished; run `secd grid run` first")
    records = [json.loads((pathlib.Path(c.run_dir) / "grid.json").read_text())
               for c in spec.cells() if (pathlib.Path(c.run_dir) / "grid.json").exists()]
    devices = sorted({r["device"] for r in records}) or [_device()["device"]]
    commits = sorted({r["commit"] for r in records}) or [git_commit()]
    rows = table_rows(cells)
    md, csv_path = out / f"{spec.name}.md", out / f"{spec.name}.csv"
    _io.atomic_write_text(md, markdown(rows, f"grid {spec.name} ({device or ', '.join(devices)})"))
    _io.atomic_write_text(csv_path, to_csv(rows))
    plot = success_plot(cells, out / f"{spec.name}_success.png")
    clock_png = clock_plot(cells, out / f"{spec.name}_clock.png")
    run_dirs = [c.run_dir for c in spec.cells() if not c.teacher_only and c.id in {x["grid"].get("cell_id", x["grid"]["cell"]) for x in cells}]
    curves = diagnose.learning_curves(run_dirs, out / f"{spec.name}_curves.png")
    results_path = pathlib.Path(results_path) if results_path else spec.results_path
    notes = f"written by `secd grid report` from {spec.out_dir}; cells ran at commit(s) {', '.join(commits)}"
    doc = results_lib.write(results_path, spec.name, device or " / ".join(devices), ", ".join(commits), cells, notes)
    return {"markdown": str(md), "csv": str(csv_path), "success_png": plot, "clock_png": clock_png, "curves_png": curves["png"],
            "results": str(results_path), "doc": doc}


# --------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="secd grid", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the unfinished cells (resumable; teachers first)")
    r.add_argument("spec")
    r.add_argument("--only", action="append", default=[], metavar="CELL[,CELL...]")
    r.add_argument("--max-cells", type=int, default=None)
    r.add_argument("--placement", choices=PLACEMENTS, default="sequential",
                   help="sequential: one cell at a time here (default); per-device: one cell per local device, "
                        "side by side in worker processes; shard: each cell data-parallel over every device")
    r.add_argument("--workers", type=int, default=None,
                   help="per-device: cells run side by side (default: the local devices x --cells-per-device; "
                        "on the CPU any number)")
    r.add_argument("--cells-per-device", type=int, default=1,
                   help="per-device on GPUs: cells that share one card, each with its share of its memory")
    r.add_argument("--keep-checkpoints", choices=KEEP_CHECKPOINTS, default="last",
                   help="what a finished cell keeps: all its checkpoints; last: best.npz and the newest "
                        "(default); best: best.npz only (~3 GB per full-size 3-seed cell)")
    s = sub.add_parser("status", help="each cell's state")
    s.add_argument("spec")
    t = sub.add_parser("report", help="tables, plots and experiments/results/<name>.json")
    t.add_argument("spec")
    t.add_argument("--out", default=None, help="tables and plots folder (default: <out_dir>/report)")
    t.add_argument("--results", default=None, help="results file (default: experiments/results/<name>.json)")
    t.add_argument("--device", default=None, help="device text of the results file (default: the cells' devices)")
    a = p.parse_args(argv)
    spec = load_spec(a.spec)
    if a.cmd == "run":
        only = [c for item in a.only for c in item.split(",") if c]
        if (a.workers is not None or a.cells_per_device != 1) and a.placement != "per-device":
            raise ValueError("--workers and --cells-per-device go with --placement per-device")
        failed: dict[str, str] = {}
        if a.placement == "per-device":
            worked, failed = run_per_device(a.spec, only=only, max_cells=a.max_cells, workers=a.workers,
                                            cells_per_device=a.cells_per_device, keep_checkpoints=a.keep_checkpoints)
        else:
            worked = run(spec, only=only, max_cells=a.max_cells, placement=a.placement,
                         keep_checkpoints=a.keep_checkpoints)
        print("\n".join(status_lines(spec)))
        print(f"ran {len(worked)} cell(s): {', '.join(worked) or 'none'}")
        if failed:
            print("failed: " + "; ".join(f"{k} ({v})" for k, v in failed.items()))
            return 1
    elif a.cmd == "status":
        print("\n".join(status_lines(spec)))
    else:
        out = report(spec, out_dir=a.out, results_path=a.results, device=a.device)
        print(pathlib.Path(out["markdown"]).read_text())
        for k in ("markdown", "csv", "success_png", "clock_png", "curves_png", "results"):
            if out[k] is not None:
                print(f"{k}: {out[k]}")
    return 0


if __name__ == "__main__":  # a per-device worker (`python -m experiments.grid run SPEC --only CELL`)
    try:
        sys.exit(main())
    except KeyboardInterrupt as exc:  # stopped with a checkpoint (progress.Interrupted): one line, not a traceback
        print(f"secd grid: {exc or 'interrupted'}", file=sys.stderr)
        sys.exit(130)
