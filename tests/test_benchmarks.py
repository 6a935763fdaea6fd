"""Smoke tests of benchmarks/: each bench_*.py runs as a module from the repository root,
`python -m benchmarks.bench_X --quick --out FILE`, exits 0 and writes the JSON the full run writes
(the keys of its measured file in benchmarks/results/, which these tests only read).

`--quick` compiles with most XLA optimisations off and keeps its programs in the suite's persistent
compilation cache (benchmarks/_quick.py), so a second run of this module mostly loads them.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"

pytestmark = [pytest.mark.slow]


def _snapshot() -> dict:
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(RESULTS.iterdir())}


@pytest.fixture
def results_untouched():
    """`--quick` with an explicit --out never writes into benchmarks/results/."""
    before = _snapshot()
    yield
    assert _snapshot() == before, "a --quick run wrote into benchmarks/results/"


def _run(module: str, out: pathlib.Path, *args: str, timeout: float = 1800) -> dict:
    env = dict(os.environ)
    env.pop("MUJOCO_GL", None)  # nothing here renders
    cmd = [sys.executable, "-m", f"benchmarks.{module}", "--quick", "--out", str(out), *args]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{' '.join(cmd)} exited {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-5000:]}"
    return json.loads(out.read_text())


def _reference(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def _has_keys(got: dict, ref: dict, where: str, ignore: tuple[str, ...] = ()) -> None:
    missing = sorted(set(ref) - set(got) - set(ignore))
    assert not missing, f"{where}: keys of the measured results missing from the quick run: {missing}"


def _measured_rows(rows: list[dict], key: str = "physics_steps_per_s") -> list[dict]:
    return [r for r in rows if key in r]


def test_bench_decoder(tmp_path, results_untouched):
    res = _run("bench_decoder", tmp_path / "decoder.json")
    for ref in ("decoder_cpu.json", "decoder_gpu_h100.json"):
        _has_keys(res, _reference(ref), ref)
    assert res["batch"] == 8 and res["quick"]["jax_disable_most_optimizations"] is True
    assert res["custom_vjp_ms"] > 0 and res["autodiff_ms"] > 0


def test_bench_baselines(tmp_path, results_untouched):
    res = _run("bench_baselines", tmp_path / "baselines.json")
    ref = _reference("baselines_gpu_h100.json")
    _has_keys(res, ref, "baselines", ignore=("note",))  # 'note': written by hand into the measured file
    assert res["network"]["down_dims"] == [8, 16]
    assert list(res["methods"]) == ["secd", "onedp-s"]
    ref_rows = ref["methods"]
    common = set.intersection(*(set(r) for r in ref_rows.values()))
    for name, row in res["methods"].items():
        _has_keys(row, ref_rows.get(name, dict.fromkeys(common)), f"methods.{name}")
        assert row["nfe"] == 1 and row["latency_ms_median"] > 0 and row["train_step_ms"] > 0
    assert res["methods"]["onedp-s"]["params"] > res["methods"]["secd"]["params"]  # student + its teacher


@pytest.mark.mjx
def test_bench_envs(tmp_path, results_untouched):
    res = _run("bench_envs", tmp_path / "envs.json")
    single = _reference("envs_success_cpu.json")  # one run's document (this one --mode success)
    _has_keys(res, single, "envs")
    merged = _reference("envs_gpu_h100.json")  # --merge of several runs
    for kind in ("mjx", "c_mujoco", "levers"):
        rows = _measured_rows(res[kind])
        assert rows, f"no measured {kind} row: {res[kind]}"
        ref_rows = _measured_rows(merged[kind])
        common = set.intersection(*(set(r) for r in ref_rows)) - {"episode"}
        for r in rows:
            _has_keys(r, dict.fromkeys(common), kind)
            assert r.get("finite", True) is True
    table = [r for r in res["mjx"] if "episode" in r]
    assert table and 0.0 <= table[0]["episode"]["expert_success"] <= 1.0
    assert {r["ctrl"] for r in res["c_mujoco"]} == {"held", "replay"}
    assert res["levers"][0]["config"] == "iter3_ls4" and "c_mujoco_held_same_model" in res["levers"][0]
    _has_keys(res["speedup"]["cup_place"], merged["speedup"]["cup_place"], "speedup")

    # --merge (how the measured file was made) of the quick document gives the measured file's keys
    out = tmp_path / "merged.json"
    p = subprocess.run([sys.executable, "-m", "benchmarks.bench_envs", "--merge", str(tmp_path / "envs.json"),
                        "--note", "quick", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(out.read_text())
    _has_keys(got, merged, "envs --merge")
    _has_keys(got["speedup"]["cup_place"], merged["speedup"]["cup_place"], "envs --merge speedup")


@pytest.mark.mjx
def test_bench_pipeline(tmp_path, results_untouched):
    res = _run("bench_pipeline", tmp_path / "pipeline.json")
    ref = _reference("pipeline_gpu_h100.json")
    evals_ref = [k for k in ref if k.startswith("eval_")]
    _has_keys(res, ref, "pipeline", ignore=tuple(evals_ref))  # the quick run evaluates 8 episodes
    evals = [k for k in res if k.startswith("eval_")]
    assert evals == ["eval_8"]
    for k in ("train_1_seed", "train_4_seed", *evals):
        assert "error" not in res[k], res[k]["error"] if "error" in res[k] else ""
        _has_keys(res[k], ref[k if k in ref else evals_ref[0]], k)
    assert res["network"] == [16, 32]


def test_bench_policy(tmp_path, results_untouched):
    pytest.importorskip("torch")  # the PyTorch reference child
    res = _run("bench_policy", tmp_path / "policy.json")
    ref = _reference("policy_gpu_h100.json")
    _has_keys(res, ref, "policy", ignore=("previous_session",))  # only with --previous
    assert "error" not in res["torch"], res["torch"]
    _has_keys(res["torch"], ref["torch"], "torch")
    assert res["torch"]["down_dims"] == [16, 32]
    for fs, child in res["jax"].items():
        assert "error" not in child, (fs, child)
        _has_keys(child, ref["jax"]["default"], f"jax.{fs}")
        assert child["down_dims"] == [16, 32]
        for name, r in {**child["sample_batch1"], **child["train_step"]}.items():
            assert "error" not in r, (fs, name, r)
    assert "default" in res["jax"] and all(res["flag_sets"][fs]["accepted"] for fs in res["jax"])
    assert res["jax"]["default"]["train_step"]["float32/im2col/bf16params"]["loss_finite"] is True
    _has_keys(res["ratios"], dict.fromkeys(["note", "summary", "default:sample:float32/xla"]), "ratios")


@pytest.mark.mjx
def test_bench_backends(tmp_path, results_untouched):
    """The JAX backend's rows only (warp-lang is an optional extra, and slow on the CPU)."""
    res = _run("bench_backends", tmp_path / "backends.json", "--impls", "jax", "--no-first-use")
    assert res["device"].startswith("cpu") and res["first_use"] == {}
    (row,) = _measured_rows(res["expert"])
    assert (row["task"], row["impl"], row["batch"]) == ("cup_place", "jax", 4)
    assert 0.0 <= row["episode"]["expert_success"] <= 1.0
    assert {r["ctrl"] for r in _measured_rows(res["c_mujoco"])} == {"held", "replay"}
    (pol,) = res["policy"]
    assert "error" not in pol, pol.get("error")
    assert pol["env_steps_per_s_scheduled"] > 0
    sp = res["speedup"]["cup_place"]["jax"]
    assert sp["over_c"] == pytest.approx(sp["mjx_physics_steps_per_s"] / sp["c_physics_steps_per_s"])


def test_bench_sweep(tmp_path, results_untouched):
    res = _run("bench_sweep", tmp_path / "sweep.json")
    assert res["failed"] == {} and res["sweep"]["members"] == 4 and res["quick"] is True
    assert set(res["cases"]) == {"swept", "sequential", "seeds_1/xla", "seeds_2/xla", "seeds_1/im2col", "seeds_2/im2col"}
    for c in res["cases"].values():
        assert c["samples_per_s"] > 0 and len(c["rounds_s"]) == 2
    assert res["sweep_speedup"] == pytest.approx(res["cases"]["swept"]["samples_per_s"] / res["cases"]["sequential"]["samples_per_s"])
    for impl in ("xla", "im2col"):
        cost = res["seed_cost_vs_one_seed"][impl]
        assert cost["seeds_1"] == 1.0
        assert cost["seeds_2"] == pytest.approx(res["cases"][f"seeds_2/{impl}"]["round_s_median"]
                                                / res["cases"][f"seeds_1/{impl}"]["round_s_median"])
