"""benchmarks.bench_backends' arithmetic on a synthetic run: the speed-up pairs each backend's best row
with the best C MuJoCo row on the SAME model, and the headline rows follow from it."""

import pytest

from benchmarks import bench_backends, summary

DEVICE = "NVIDIA H100 80GB HBM3"


def _res():
    expert = [
        {"task": "cup_place", "impl": "jax", "batch": 8192, "physics_steps_per_s": 2.0e6},
        {"task": "cup_place", "impl": "jax", "batch": 32768, "physics_steps_per_s": 2.6e6},
        {"task": "cup_place", "impl": "warp", "batch": 8192, "physics_steps_per_s": 3.0e6},
        {"task": "cup_place", "impl": "warp", "batch": 131072, "error": "XlaRuntimeError: out of memory"},
        {"task": "conveyor_cup", "impl": "jax", "batch": 8192, "physics_steps_per_s": 1.3e6},
        {"task": "conveyor_cup", "impl": "warp", "batch": 8192, "skipped": "time budget"},
    ]
    c = [
        {"task": "cup_place", "impl": "jax", "ctrl": "held", "threads": 16, "physics_steps_per_s": 1.0e6},
        {"task": "cup_place", "impl": "jax", "ctrl": "replay", "threads": 16, "physics_steps_per_s": 0.8e6},
        # the warp scene is another model (true cylinders): its own, slower C row
        {"task": "cup_place", "impl": "warp", "ctrl": "replay", "threads": 16, "physics_steps_per_s": 0.5e6},
        {"task": "conveyor_cup", "impl": "jax", "ctrl": "held", "threads": 16, "error": "boom"},
        {"task": "conveyor_cup", "impl": "jax", "ctrl": "replay", "threads": 16, "physics_steps_per_s": 0.65e6},
    ]
    policy = [
        {"task": "cup_place", "impl": "jax", "episodes": 8192, "env_steps_per_s_scheduled": 9.0e5},
        {"task": "cup_place", "impl": "warp", "episodes": 8192, "env_steps_per_s_scheduled": 1.1e6},
        {"task": "conveyor_cup", "impl": "jax", "episodes": 8192, "env_steps_per_s_scheduled": 4.0e5},
        {"task": "conveyor_cup", "impl": "warp", "error": "Traceback ..."},
    ]
    return {"device": DEVICE, "commit": "abc123", "expert": expert, "c_mujoco": c, "policy": policy}


def test_speedups_pair_the_best_rows_of_the_same_model():
    sp = bench_backends.speedups(_res())
    assert sorted(sp) == ["conveyor_cup", "cup_place"]
    assert sorted(sp["cup_place"]) == ["jax", "warp"]
    jax_row = sp["cup_place"]["jax"]
    assert jax_row["batch"] == 32768 and jax_row["c_ctrl"] == "held"
    assert jax_row["over_c"] == pytest.approx(2.6)
    assert sp["cup_place"]["warp"]["over_c"] == pytest.approx(6.0)  # against the warp model's own C row
    assert sp["conveyor_cup"] == {"jax": {"batch": 8192, "mjx_physics_steps_per_s": 1.3e6,
                                          "c_physics_steps_per_s": 0.65e6, "c_ctrl": "replay", "c_threads": 16,
                                          "over_c": pytest.approx(2.0)}}


def test_speedups_skip_a_backend_without_a_c_row():
    res = _res()
    res["c_mujoco"] = [r for r in res["c_mujoco"] if r["impl"] != "warp"]
    assert "warp" not in bench_backends.speedups(res)["cup_place"]


def test_summary_rows_are_valid_headline_rows(tmp_path):
    res = _res()
    res["speedup"] = bench_backends.speedups(res)
    rows = bench_backends.summary_rows(res, "benchmarks/results/backends_gpu_h100.json")
    by = {r["name"]: r for r in rows}
    assert sorted(by) == ["eval_policy_ctrl_steps_per_s", "mjx_speedup_conveyor_cup", "mjx_speedup_cup_place"]
    assert by["mjx_speedup_cup_place"]["value"] == pytest.approx(6.0)  # the faster backend
    assert "warp at 8192 worlds" in by["mjx_speedup_cup_place"]["unit"]
    # the slower task's best backend: conveyor (jax 4e5; its warp row failed)
    assert by["eval_policy_ctrl_steps_per_s"]["value"] == 4.0e5
    assert "conveyor_cup, jax" in by["eval_policy_ctrl_steps_per_s"]["unit"]
    for r in rows:
        summary.check_row(r)
        assert r["device"] == DEVICE and r["commit"] == "abc123"
    assert [r["name"] for r in summary.update(rows, tmp_path / "summary.json")] == sorted(by)


def test_env_overrides_size_warp_contacts_for_the_batch():
    pytest.importorskip("mujoco.mjx")
    assert bench_backends.env_overrides("cup_place", "jax", 4096) == {"impl": "jax"}
    assert bench_backends.env_overrides("cup_place", "warp_surfacevel") is None  # a conveyor-only variant
    small = bench_backends.env_overrides("cup_place", "warp", 8)
    big = bench_backends.env_overrides("cup_place", "warp", 8192)
    assert small["impl"] == big["impl"] == "warp"
    assert big["naconmax"] == small["naconmax"] * 1024 > 0
