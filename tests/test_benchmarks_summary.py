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
