"""Every committed grid spec (experiments/specs/*) loads, builds every cell's config and every eval
condition's config of the cells it applies to, without running anything (issue #12 item 5)."""

from __future__ import annotations

import pathlib

import pytest

from experiments import grid
from secd_jax import config as config_lib, experiment

SPECS = sorted((pathlib.Path(__file__).resolve().parents[1] / "experiments" / "specs").glob("*.[jp][sy]*"))
TABLE1 = {"secd-D", "secd-A", "dp-ddim16", "onedp-s", "flow-9", "mp1", "cp"}
TASKS = {"cup_place", "conveyor_cup"}


def _load(name):
    return grid.load_spec(next(p for p in SPECS if p.stem == name))


TABLE_SPECS = ("sim_table1", "sim_ablation", "pairs", "delay")  # the paper's tables (issue #12)


def test_the_four_specs_are_committed():
    assert {p.stem for p in SPECS} >= set(TABLE_SPECS)


@pytest.mark.parametrize("path", SPECS, ids=lambda p: p.name)
def test_every_cell_and_condition_builds_and_is_sized_for_one_gpu_call(path):
    spec = grid.load_spec(path)  # validates every cell's config and every (cell, condition) it applies to
    table = path.stem in TABLE_SPECS  # the others are diagnostic grids (one seed, shorter runs)
    assert spec.name == path.stem and spec.notes and (spec.seeds == 3 or not table)  # notes: the sizing reasoning
    for cell in spec.cells():
        cfg = grid.cell_config(spec, cell)
        assert cfg.task.name in TASKS and cfg.train.seeds == spec.seeds
        net = experiment.backbone_config(cfg.policy).network
        assert net.down_dims == (256, 512, 1024) and net.compute_dtype == "bfloat16" and net.fuse_film
        assert cfg.eval.num_episodes == 1000
        if table:  # each task on its own preset, each method with that preset's recipe for it (steps too)
            preset = cell.preset or spec.preset
            assert preset == cfg.task.name, cell.id
            assert cfg.train.steps == config_lib.from_preset(preset, [f"policy_name={cfg.policy_name}"]).train.steps
        assert cfg.run.checkpoint_every * cfg.train.steps_per_iter == 2500
        # evaluated every 2500 steps; an implicit teacher once, at its last step (grid.cell_config)
        period = cfg.train.steps if cell.teacher_only else 2500
        assert cfg.run.eval_every * cfg.train.steps_per_iter == period, cell.id
        for cond in spec.conditions(cell):
            ccfg = grid.condition_config(spec, cell, cond)
            assert ccfg.train == cfg.train and ccfg.policy == cfg.policy  # evaluation only


def test_sim_table1_and_its_latency_conditions():
    spec = _load("sim_table1")
    cells = [c for c in spec.cells() if not c.teacher_only]
    assert {(c.task, c.method) for c in cells} == {(t, m) for t in TASKS for m in TABLE1}
    delays = {}
    for cell in cells:
        conds = {c.name for c in spec.conditions(cell)}
        assert conds == ({"paper_robot", "h100_batch1"} if cell.task == "conveyor_cup" else set())
        for cond in spec.conditions(cell):
            res = experiment.eval_delay(grid.condition_config(spec, cell, cond))
            assert res["latency"]["control_period_ms"] == 50.0
            delays[(cond.name, cell.method)] = res["inference_delay"]
    assert delays[("paper_robot", "dp-ddim16")] == 6  # 252 ms at 20 Hz: the timing the paper blames for DP's 0%
    assert all(delays[("paper_robot", m)] == 1 for m in ("secd-D", "secd-A", "onedp-s"))
    assert all(delays[("h100_batch1", m)] == 1 for m in TABLE1)  # every measured batch-1 latency is < 50 ms


def test_ablation_pairs_and_delay_reuse_the_trained_cells():
    t1, abl, pairs, delay = (_load(n) for n in ("sim_table1", "sim_ablation", "pairs", "delay"))
    assert {c.method for c in abl.cells()} == {"secd-A", "secd-B", "secd-C", "secd-D"}
    assert {c.task for c in abl.cells()} == TASKS
    runs = lambda spec: {c.run_dir: (c.preset or spec.preset, c.overrides) for c in spec.cells()}
    # shared run directories hold the same cell: the same overrides, so a cell trains once for every spec
    for a, b in ((t1, abl), (pairs, abl), (delay, t1)):
        shared = set(runs(a)) & set(runs(b))
        assert shared and all(runs(a)[d] == runs(b)[d] for d in shared)
    assert set(runs(pairs)) <= set(runs(abl)) and set(runs(delay)) == set(runs(t1))
    assert {c.method for c in pairs.cells()} == {"secd-D", "secd-B"} and {c.task for c in pairs.cells()} == {"conveyor_cup"}
    gaps = []
    for cond in pairs.eval:
        env = dict(grid.condition_config(pairs, pairs.cells()[0], cond).task.env)
        assert env["pair_prob"] == 1.0 and env["gap_min"] == env["gap_max"]
        gaps.append(env["gap_min"])
    assert gaps == sorted(gaps) and len(gaps) >= 4
    assert [experiment.eval_delay(grid.condition_config(delay, delay.cells()[0], c))["inference_delay"]
            for c in delay.eval] == [0, 1, 2, 3, 4]
