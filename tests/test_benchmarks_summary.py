"""benchmarks.summary: the headline-figures file (schema of the speed issue), each benchmark's rows
replaced and every other row kept."""

import json

import pytest

from benchmarks import summary


def _row(name, value=1.5, **kw):
    return {"name": name, "value": value, "unit": "x", "device": "NVIDIA H100 80GB HBM3", "commit": "abc123",
            "source": "benchmarks/results/policy_gpu_h100.json", **kw}


def test_update_replaces_its_rows_and_keeps_the_others(tmp_path):
    path = tmp_path / "summary.json"
    summary.update([_row("sample_b1_ms", 0.8), _row("train_bf16_speedup_per_call", 3.4)], path)
    rows = summary.update([_row("sample_b1_ms", 0.25, commit="def456"), _row("mjx_speedup_cup_place", 4.2)], path)
    assert [r["name"] for r in rows] == ["mjx_speedup_cup_place", "sample_b1_ms", "train_bf16_speedup_per_call"]
    by = {r["name"]: r for r in json.loads(path.read_text())["metrics"]}
    assert by["sample_b1_ms"]["value"] == 0.25 and by["sample_b1_ms"]["commit"] == "def456"
    assert by["train_bf16_speedup_per_call"]["value"] == 3.4  # another benchmark's row, untouched
    assert set(by["mjx_speedup_cup_place"]) == set(summary.FIELDS)
    assert summary.load(path) == rows


@pytest.mark.parametrize("bad, match", [
    ({"value": float("nan")}, "finite"),
    ({"value": True}, "finite"),
    ({"value": "3x"}, "finite"),
    ({"device": ""}, "device"),
    ({"extra": 1}, "unknown"),
])
def test_bad_rows_are_refused_and_the_file_is_left_alone(tmp_path, bad, match):
    path = tmp_path / "summary.json"
    summary.update([_row("a")], path)
    before = path.read_text()
    with pytest.raises(ValueError, match=match):
        summary.update([_row("b", **bad)], path)
    assert path.read_text() == before


def test_a_missing_field_and_a_duplicate_name_are_refused(tmp_path):
    row = _row("a")
    del row["source"]
    with pytest.raises(ValueError, match="missing \\['source'\\]"):
        summary.check_row(row)
    with pytest.raises(ValueError, match="twice"):
        summary.update([_row("a"), _row("a")], tmp_path / "s.json")
    (tmp_path / "dup.json").write_text(json.dumps({"metrics": [_row("a"), _row("a")]}))
    with pytest.raises(ValueError, match="more than once"):
        summary.load(tmp_path / "dup.json")


def test_the_committed_summary_is_valid_and_names_files_that_exist():
    rows = summary.load()
    for r in rows:
        assert (summary.ROOT / r["source"]).exists(), r


def test_cli_check(tmp_path, capsys):
    path = tmp_path / "summary.json"
    summary.update([_row("sample_b1_ms", 0.3)], path)
    assert summary.main(["--path", str(path)]) == 0
    assert "`sample_b1_ms`" in capsys.readouterr().out
    path.write_text("{\"metrics\": 3}")
    assert summary.main(["--path", str(path), "--check"]) == 1
    assert "metrics" in capsys.readouterr().err


# ------------------------------------------------------------ bench_policy's rows (issue #15's names)


def _policy_result():
    """A bench_policy result of two flag sets, in the keys the benchmark writes."""
    kind = "NVIDIA H100 80GB HBM3"
    return {
        "commit": "abc1234",
        "torch": {"train_step_800_eager_bf16_autocast_ms": 36.0, "train_step_800_eager_bf16_autocast_ms_loop20": 32.0},
        "jax": {
            "default": {"device_kind": kind,
                        "sample_batch1": {"bfloat16/im2col": {"median_ms": 0.80}, "float32/xla": {"error": "x"}},
                        "train_step": {"bfloat16/im2col": {"ms": 10.0}, "bfloat16/im2col/bf16params": {"ms": 5.0},
                                       "float32/im2col": {"ms": 7.0}}},
            "cmdbuf_min1": {"device_kind": kind,
                            "sample_batch1": {"bfloat16/im2col/flat": {"median_ms": 0.73}},
                            "train_step": {"bfloat16/im2col/flat": {"ms": 9.0, "pipelined_ms_per_step": 8.8},
                                           "bfloat16/im2col": {"ms": 9.5, "pipelined_ms_per_step": 9.2},
                                           "bfloat16/im2col/scan": {"ms": 8.0},
                                           "bfloat16/im2col/scan/flat": {"ms": 8.5}}},
        },
    }


def test_bench_policy_summary_rows_pick_the_best_variant_against_its_own_torch_reference():
    from benchmarks import bench_policy

    rows = {r["name"]: r for r in bench_policy.summary_rows(_policy_result(), "benchmarks/results/p.json")}
    assert set(rows) == {"sample_b1_ms", "train_bf16_speedup_per_call", "train_bf16_speedup_scanned"}
    assert rows["sample_b1_ms"]["value"] == 0.73 and "cmdbuf_min1:bfloat16/im2col/flat" in rows["sample_b1_ms"]["unit"]
    # per call: torch's 20-step loop with one wait over the best of 20 queued JAX calls with one wait
    # (bf16params and float32 left out)
    assert rows["train_bf16_speedup_per_call"]["value"] == pytest.approx(32.0 / 8.8)
    # scanned: torch's 20-step loop with one wait over the best scanned step
    assert rows["train_bf16_speedup_scanned"]["value"] == pytest.approx(32.0 / 8.0)
    for r in rows.values():
        summary.check_row(r)
        assert (r["device"], r["commit"], r["source"]) == ("NVIDIA H100 80GB HBM3", "abc1234", "benchmarks/results/p.json")
    # a run from before the queued timing: per call against torch's per-step-waited step
    res = _policy_result()
    for r in res["jax"]["cmdbuf_min1"]["train_step"].values():
        r.pop("pipelined_ms_per_step", None)
    old = {r["name"]: r for r in bench_policy.summary_rows(res, "s")}
    assert old["train_bf16_speedup_per_call"]["value"] == pytest.approx(36.0 / 9.0)
    assert "both waited for every step" in old["train_bf16_speedup_per_call"]["unit"]
    # a run without the torch loop gives no scanned row
    del res["torch"]["train_step_800_eager_bf16_autocast_ms_loop20"]
    assert "train_bf16_speedup_scanned" not in {r["name"] for r in bench_policy.summary_rows(res, "s")}


def test_bench_policy_mfu():
    from benchmarks import bench_policy

    # 1.6 TFLOP in 8 ms on an H100 = 200 TFLOP/s of its 989.4 dense bf16
    assert bench_policy.mfu(1.6e12, 8.0, "NVIDIA H100 80GB HBM3") == pytest.approx(200e12 / 989.4e12)
    assert bench_policy.mfu(1.6e12, 8.0, "cpu") is None and bench_policy.mfu(None, 8.0, "NVIDIA H200") is None
