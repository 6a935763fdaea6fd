"""Hyperparameter sweeps as one compiled program: values x seeds trained side by side by vmap.

A method's config splits in two. Static fields change shapes or programs (SECD's variant, H, K, L, the
network, the sampler) and need a program each. Continuous fields only scale or shape the loss
(`Policy.hparams`, e.g. SECD's lambda_clock, lambda_curve, eta, temperatures, affinity floor, neighbour
temperature) and, with the trainer's learning-rate factor 'train.lr_scale', can be traced: then one
program trains every value, as purejaxrl maps hyperparameters.

    sw = sweep.Sweep.parse({"policy.lambda_clock": [0.01, 0.1, 1.0], "train.lr_scale": [0.5, 1.0]})
    sweep.check(sw, policy)                       # names the policy traces; each value through its config
    hp, seed_index = sweep.member_hparams(sw, policy, seeds=4)   # [M] = 3 x 2 values x 4 seeds = 24
    state = train.init_states(policy, cfg, key, seed_index)      # member (v, s) starts as seed s does
    it = train.make_seeded_iteration(policy, cfg, sampler, swept=True)
    state, metrics = it(state, data, hp)                          # metrics [M, T, ...]

Members are value-major: member m = value combination m // seeds, seed m % seeds (`members`). A member
equals the unswept run of its values (its seed, the config with those values) to float rounding
(tests/test_sweep.py).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from secd_jax.policies.base import Policy

TRAIN_LR_SCALE = "train.lr_scale"


@dataclasses.dataclass(frozen=True)
class Sweep:
    """Named axes of values, crossed: axes ((dotted name, (values...)), ...) in the order given.

    Names are 'policy.<field>' (a field of `Policy.hparams`) or 'train.lr_scale' (a factor > 0 on every
    learning rate). Values are numbers; for a tuple field (SECD's temperatures) each value is a tuple of
    the field's length.
    """

    axes: tuple[tuple[str, tuple[Any, ...]], ...]

    def __post_init__(self):
        axes = []
        seen = set()
        for name, values in self.axes:
            if not isinstance(name, str) or not (name.startswith("policy.") or name == TRAIN_LR_SCALE):
                raise ValueError(f"sweep axis {name!r}: name 'policy.<field>' or {TRAIN_LR_SCALE!r}")
            if name in seen:
                raise ValueError(f"sweep axis {name!r} is given twice")
            seen.add(name)
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or len(values) == 0:
                raise ValueError(f"sweep axis {name!r} needs a non-empty list of values; got {values!r}")
            values = tuple(tuple(v) if isinstance(v, (list, tuple)) else v for v in values)
            repeated = sorted({repr(v) for v in values if values.count(v) > 1})
            if repeated:  # the same member trained twice, and two value rows of one label in every report
                raise ValueError(f"sweep axis {name!r} repeats value(s) {', '.join(repeated)}")
            axes.append((name, values))
        if not axes:
            raise ValueError("a sweep needs at least one axis")
        object.__setattr__(self, "axes", tuple(axes))

    @classmethod
    def parse(cls, spec: Mapping[str, Sequence[Any]] | Sequence[tuple[str, Sequence[Any]]] | "Sweep") -> "Sweep":
        """From {name: [values]}, from (name, values) pairs (a config's stored form; a name given twice
        is refused, not collapsed), or a Sweep."""
        if isinstance(spec, Sweep):
            return spec
        if isinstance(spec, Mapping):
            items = list(spec.items())
        elif isinstance(spec, (list, tuple)) and all(isinstance(x, (list, tuple)) and len(x) == 2 for x in spec):
            items = [tuple(x) for x in spec]
        else:
            raise ValueError(f"a sweep is {{'policy.<field>' | 'train.lr_scale': [values]}}; got {spec!r}")
        return cls(tuple((k, tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in items))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.axes)

    @property
    def num_values(self) -> int:
        """Value combinations (the product of the axes' lengths)."""
        return math.prod(len(v) for _, v in self.axes)

    def combinations(self) -> list[dict[str, Any]]:
        """Every value combination {name: value}, the last axis varying fastest."""
        return [dict(zip(self.names, combo)) for combo in itertools.product(*(v for _, v in self.axes))]

    def members(self, seeds: int) -> list[dict[str, Any]]:
        """[{'values': {name: value}, 'seed': s}] of the M = num_values x seeds members, value-major."""
        return [{"values": combo, "seed": s} for combo in self.combinations() for s in range(seeds)]

    def to_dict(self) -> dict[str, list]:
        return {n: [list(x) if isinstance(x, tuple) else x for x in v] for n, v in self.axes}


def _check_number(name: str, v: Any) -> None:
    """A swept value (or one entry of a tuple value) is a real number that float32, the dtype it is
    traced in, holds: finite, and not rounded to 0 from a nonzero value."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"sweep axis {name!r}: values must be numbers; got {v!r}")
    with np.errstate(over="ignore"):  # an overflow is what is checked for here, not a warning to give
        f32 = np.float32(v)
    if not (math.isfinite(v) and np.isfinite(f32)) or (v != 0 and f32 == 0):
        raise ValueError(f"sweep axis {name!r}: {v!r} is not a finite float32 value (swept values are traced in float32)")


def plain_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """{name: value} as JSON writes it (a tuple value, e.g. SECD's temperatures, as a list)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}


def check(sw: Sweep, policy: Policy) -> Sweep:
    """Refuse names the policy does not trace, fields its configuration never reads (in any of the
    sweep's value combinations: e.g. eta while every combination has zero alignment weights), values
    that are not finite float32 numbers, and values its config refuses (each value is applied to a copy
    of the config, whose validation runs)."""
    cfg = policy.cfg
    for name, values in sw.axes:
        for v in values:
            for x in (v if isinstance(v, tuple) else (v,)):
                _check_number(name, x)
        if name == TRAIN_LR_SCALE:
            for v in values:
                if not v > 0:
                    raise ValueError(f"sweep axis {name!r}: values must be finite numbers > 0; got {v!r}")
            continue
        field = name[len("policy."):]
        if field not in policy.hparams:
            raise ValueError(f"sweep axis {name!r}: {policy.name} traces only "
                             f"{[f'policy.{h}' for h in policy.hparams] + [TRAIN_LR_SCALE]}; other fields change "
                             "the program and need a grid axis (a program per value)")
        for v in values:
            default = getattr(cfg, field)
            if isinstance(default, tuple) != isinstance(v, tuple) or (isinstance(v, tuple) and len(v) != len(default)):
                raise ValueError(f"sweep axis {name!r}: each value must be like the config's {default!r}; got {v!r}")
            try:
                dataclasses.replace(cfg, **{field: v})
            except (TypeError, ValueError) as exc:
                raise ValueError(f"sweep axis {name!r}, value {v!r}: {exc}") from None
    if hasattr(cfg, "unused_fields"):  # a field no combination reads (another swept field may switch it on)
        fields = [n[len("policy."):] for n in sw.names if n != TRAIN_LR_SCALE]
        read = set()
        for combo in sw.combinations():
            pol = {n[len("policy."):]: v for n, v in combo.items() if n != TRAIN_LR_SCALE}
            read |= set(fields) - set(dataclasses.replace(cfg, **pol).unused_fields())
        idle = [f for f in fields if f not in read]
        if idle:
            raise ValueError(f"sweep axes {[f'policy.{f}' for f in idle]}: {policy.name}'s configuration never "
                             "reads them, in no value combination of the sweep (SECDConfig.unused_fields): it would "
                             "train the same model for every value")
    return sw


def member_hparams(sw: Sweep, policy: Policy, seeds: int) -> tuple[dict[str, jnp.ndarray], np.ndarray]:
    """The members' traced values {name: `[M]` float32 (`[M, R]` for a tuple field)} with the trainer's
    keys ('lr_scale', the policy's field names), and each member's seed index `[M]` (`members`)."""
    check(sw, policy)
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1; got {seeds}")
    members = sw.members(seeds)
    hp = {}
    for name in sw.names:
        key = "lr_scale" if name == TRAIN_LR_SCALE else name[len("policy."):]
        hp[key] = jnp.asarray(np.array([m["values"][name] for m in members], np.float32))
    return hp, np.array([m["seed"] for m in members], np.int32)


def results_by_value(sw: Sweep, seeds: int, per_member: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A swept run's results grouped by value combination: {'axes', 'seeds', 'members' [{values, seed}],
    'per_value' [{values, members [indices], across_seeds}]}, per_member: one `stats.training_report` per
    member (value-major, as trained)."""
    from secd_jax import stats

    members = sw.members(seeds)
    if len(per_member) != len(members):
        raise ValueError(f"{len(per_member)} member reports for a sweep of {len(members)} members")
    per_value = []
    for i, combo in enumerate(sw.combinations()):
        idx = list(range(i * seeds, (i + 1) * seeds))
        per_value.append({"values": plain_values(combo),
                          "members": idx, "across_seeds": stats.seeds_report([per_member[m] for m in idx])})
    return {"axes": sw.to_dict(), "seeds": seeds,
            "members": [{"values": plain_values(m["values"]),
                         "seed": m["seed"]} for m in members],
            "per_value": per_value}


def member_config(sw: Sweep, cfg, member: Mapping[str, Any]):
    """The unswept ExperimentConfig-like `cfg` (fields .policy and .train) a member equals: its policy
    values set, its lr_scale folded into every learning rate (lr, encoder_lr, lr_groups)."""
    values = member["values"]
    pol = {n[len("policy."):]: v for n, v in values.items() if n != TRAIN_LR_SCALE}
    new = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, **pol)) if pol else cfg
    if TRAIN_LR_SCALE in values:
        f = float(values[TRAIN_LR_SCALE])
        t = new.train
        new = dataclasses.replace(new, train=dataclasses.replace(
            t, lr=t.lr * f, encoder_lr=None if t.encoder_lr is None else t.encoder_lr * f,
            lr_groups=tuple((k, v * f) for k, v in t.lr_groups)))
    return new


def member_of(cfg, index: int) -> tuple[dict[str, Any], Any]:
    """({'values': {name: value}, 'seed': s}, the unswept config it equals) of member `index` of the
    swept run configured by `cfg` (an ExperimentConfig with train.sweep): what a report of one member
    (`secd diagnose --seed-index`) must read its settings from, not the run's base config."""
    if not cfg.train.sweep:
        raise ValueError("the run has no train.sweep")
    sw = Sweep.parse(cfg.train.sweep)
    members = sw.members(cfg.train.seeds)
    if not 0 <= index < len(members):
        raise ValueError(f"member index must lie in [0, {len(members) - 1}]; got {index}")
    m = members[index]
    return {"values": plain_values(m["values"]), "seed": m["seed"]}, member_config(sw, cfg, m)
