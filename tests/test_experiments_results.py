"""experiments.results: cells read from run directories, the results schema, the README table."""

import json

import pytest

from experiments import results


def _fake_run(tmp_path, curves, episodes=100):
    run = tmp_path / "run"
    run.mkdir()
    cfg = {"task": {"name": "cup_place", "num_demos": 200, "env": [], "obs_keys": None, "obs_min_range": 0.05,
                    "action_min_range": 0.05},
           "policy_name": "secd", "policy": {"network": {"down_dims": [256, 512, 1024]}},
           "train": {"steps": 300, "batch_size": 100, "lr": 1e-4, "warmup": 500, "schedule": "cosine"},
           "eval": {"n_execute": 8, "inference_delay": 0, "episode_length": None, "seed": 100000}}
    (run / "config.json").write_text(json.dumps(cfg))
    rows = [{"kind": "train", "step": 100, "loss": [0.1] * len(curves)}]
    for i, step in enumerate((100, 200, 300)):
        per_seed = [{"episodes": episodes, "success_rate": c[i], "success_ci95": [c[i] - 0.05, c[i] + 0.05]} for c in curves]
        rows.append({"kind": "eval", "step": step, "per_seed": per_seed})
    rows.append(rows[-1])  # a resumed run writes its last evaluation again: counted once
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return run


def test_cell_reads_best_final_and_curve_per_seed(tmp_path):
    run = _fake_run(tmp_path, [[0.2, 0.9, 0.7], [0.5, 0.6, 0.8]])
    cell = results.cell_from_run(run, method="secd-D")
    assert cell["method"] == "secd-D" and cell["task"] == "cup_place" and cell["seeds"] == 2
    assert cell["episodes"] == 100 and cell["steps"] == 300
    assert [p["best"] for p in cell["per_seed"]] == [0.9, 0.8]
    assert cell["per_seed"][0]["best_step"] == 200 and cell["per_seed"][0]["curve"] == [[100, 0.2], [200, 0.9], [300, 0.7]]
    assert cell["per_seed"][1]["final_five_mean"] == pytest.approx((0.5 + 0.6 + 0.8) / 3)
    assert cell["best_mean"] == pytest.approx(0.85)


def test_results_file_round_trip_and_readme_block(tmp_path):
    run = _fake_run(tmp_path, [[0.2, 0.9, 0.7]])
    out = tmp_path / "res" / "x.json"
    assert results.main(["collect", "--name", "x", "--device", "test-device", "--commit", "abc",
                         "--cell", f"cup_place:dp-ddim16:{run}", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert {"name", "device", "commit", "cells"} <= set(doc) and doc["cells"][0]["method"] == "dp-ddim16"
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{results.README_BEGIN}\nold\n{results.README_END}\noutro\n")
    results.rewrite_readme(readme, results.load([out]))
    text = readme.read_text()
    assert "old" not in text and "| cup_place | dp-ddim16 |  | 0.900 [0.850, 0.950] |" in text
    assert text.startswith("intro\n") and text.endswith("outro\n") and "test-device" in text


def test_a_cell_names_the_policy_settings_that_differ_from_the_methods_defaults(tmp_path):
    """Two SECD-D runs that differ in lambda and the latent scale show it in their cells and table rows;
    the network, the variant and unchanged fields are not repeated there, and neither are the fields the
    variant never reads (a native-drifting or C cell under the cup_place preset has lambda 0.1 in its
    config but trains without alignment losses; the tables used to list it)."""
    from secd_jax import config as config_lib
    from secd_jax.policies import SECDConfig

    run = _fake_run(tmp_path, [[0.2, 0.9, 0.7]])
    cfg = json.loads((run / "config.json").read_text())
    cfg["policy"] = config_lib.to_dict(SECDConfig(variant="D", lambda_clock=0.1, lambda_curve=0.1, latent_scale=0.0))
    (run / "config.json").write_text(json.dumps(cfg))
    (run / "data.json").write_text(json.dumps({"demos": "d.hdf5", "episodes": 2500}))
    cell = results.cell_from_run(run, method="secd-D")
    assert cell["policy_settings"] == {"lambda_clock": 0.1, "lambda_curve": 0.1, "latent_scale": 0.0}
    doc = {"name": "x", "device": "dev", "commit": "abc", "cells": [cell], "_path": "x.json"}
    assert "| secd-D | lambda_clock=0.1, lambda_curve=0.1, latent_scale=0.0, 2500 demos | 0.900" in results.markdown_table([doc])
    for variant, shown in (("A", {"latent_scale": 0.0}), ("B", {"lambda_curve": 0.1, "latent_scale": 0.0, "curve_head_init": "default"}),
                           ("C", {"latent_scale": 0.0, "curve_head_init": "default"})):
        cfg["policy"] = config_lib.to_dict(SECDConfig(variant=variant, lambda_clock=0.1, lambda_curve=0.1, latent_scale=0.0,
                                                      curve_head_init="default"))
        (run / "config.json").write_text(json.dumps(cfg))
        assert results.cell_from_run(run)["policy_settings"] == shown, variant
    # the neighbour settings count only with neighbour positives; B reads neither eps nor eta
    cfg["policy"] = config_lib.to_dict(SECDConfig(variant="B", eps=1e-3, eta=1e-3, positive_temperature=2.0))
    (run / "config.json").write_text(json.dumps(cfg))
    assert results.cell_from_run(run)["policy_settings"] == {}
    cfg["policy"] = config_lib.to_dict(SECDConfig(variant="D", eps=1e-3, positives="neighbors", num_positives=4,
                                                  positive_temperature=2.0))
    (run / "config.json").write_text(json.dumps(cfg))
    assert results.cell_from_run(run)["policy_settings"] == {"eps": 1e-3, "positives": "neighbors", "num_positives": 4,
                                                             "positive_temperature": 2.0}
    cfg["policy"] = config_lib.to_dict(SECDConfig())
    (run / "config.json").write_text(json.dumps(cfg))
    assert results.cell_from_run(run)["policy_settings"] == {}
    cfg["policy_name"] = "not-a-family"
    (run / "config.json").write_text(json.dumps(cfg))
    assert results.cell_from_run(run)["policy_settings"] == {}


def test_bad_inputs_are_named(tmp_path, capsys):
    assert results.main(["collect", "--name", "x", "--device", "d", "--cell", "nonsense", "--out", str(tmp_path / "o.json")]) == 2
    assert "TASK:METHOD:RUN_DIR" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no metrics.jsonl"):
        results.cell_from_run(tmp_path)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a results file"):
        results.load([tmp_path / "bad.json"])


def test_a_remote_log_unpacks_into_a_run_directory(tmp_path):
    run = _fake_run(tmp_path, [[0.1, 0.4, 0.3]])
    log = tmp_path / "remote.log"
    evals = [l for l in (run / "metrics.jsonl").read_text().splitlines() if '"kind": "eval"' in l]
    log.write_text("[secd] training...\n" + "\n".join(evals) + "\nCONFIG " + json.dumps(json.loads((run / "config.json").read_text())) + "\n")
    out = results.unpack_log(log, tmp_path / "unpacked")
    assert results.cell_from_run(out)["per_seed"][0]["curve"] == results.cell_from_run(run)["per_seed"][0]["curve"]
    (tmp_path / "empty.log").write_text("nothing\n")
    with pytest.raises(ValueError, match="no CONFIG"):
        results.unpack_log(tmp_path / "empty.log", tmp_path / "x")


def test_a_run_killed_before_its_results_still_names_its_demos_from_data_json(tmp_path):
    """A run stopped by a time limit after its last evaluation has no results.json; its cell must still
    say what it learned from (data.json is written when training starts). With task.demos given, the
    config's num_demos / demo_noise (what generating would have made) are not reported as the data."""
    run = _fake_run(tmp_path, [[0.2, 0.9, 0.7]])
    cfg = json.loads((run / "config.json").read_text())
    cfg["task"].update(demos="demos_1000.hdf5", demo_noise=1.0)
    (run / "config.json").write_text(json.dumps(cfg))
    assert results.cell_from_run(run)["data"] is None
    info = {"demos": "demos_1000.hdf5", "episodes": 1000, "train_episodes": 980, "val_episodes": 20, "frames": 50385,
            "obs_keys": ["tcp_pos"], "generator": {"seed": 0, "noise": 0.3, "attempts": 1024, "success_rate": 1.0}}
    (run / "data.json").write_text(json.dumps(info))
    cell = results.cell_from_run(run)
    assert cell["data"] == {"demos": "demos_1000.hdf5", "episodes": 1000, "train_episodes": 980, "val_episodes": 20,
                            "frames": 50385, "generator_noise": 0.3, "generator_seed": 0, "generator_success_rate": 1.0}
    assert "num_demos" not in cell["task_config"] and "demo_noise" not in cell["task_config"]
    # a run older than data.json: results.json's data, when it finished
    (run / "data.json").unlink()
    (run / "results.json").write_text(json.dumps({"data": dict(info, episodes=64)}))
    assert results.cell_from_run(run)["data"]["episodes"] == 64
    # generated demos (no task.demos): the config's count is what was made
    cfg["task"]["demos"] = None
    (run / "config.json").write_text(json.dumps(cfg))
    assert results.cell_from_run(run)["task_config"]["num_demos"] == 200


def test_git_commit_prefers_secd_commit_over_a_stale_checkout(tmp_path, monkeypatch):
    """A tree copied to another machine may carry an older .git (seen on the device machine: results of
    the tree at 9062e04 stamped with its session's first commit); SECD_COMMIT names the tree itself."""
    import subprocess

    from experiments.results import git_commit

    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q",
                    "--allow-empty", "-m", "old"], check=True)
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    monkeypatch.delenv("SECD_COMMIT", raising=False)
    assert git_commit(tmp_path) == head
    monkeypatch.setenv("SECD_COMMIT", "9062e04abc")
    assert git_commit(tmp_path) == "9062e04abc"
    monkeypatch.delenv("SECD_COMMIT")
    assert git_commit(tmp_path / "nowhere") == "unknown"


def test_a_swept_run_gives_one_cell_per_value_over_its_own_members(tmp_path):
    """train.sweep trains value combinations x seeds side by side (value-major); a table cell must not
    average different values: cells_from_run splits them, cell_from_run refuses to mix them."""
    run = _fake_run(tmp_path, [[0.1, 0.2, 0.3], [0.2, 0.3, 0.4], [0.7, 0.9, 0.8], [0.6, 0.8, 1.0]])
    cfg = json.loads((run / "config.json").read_text())
    cfg["train"].update(seeds=2, sweep=[["policy.lambda_clock", [0.01, 1.0]]])
    cfg["policy"].update(lambda_clock=1.0)
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="swept run"):
        results.cell_from_run(run, method="secd-D")
    low, high = results.cells_from_run(run, method="secd-D")
    assert [p["best"] for p in low["per_seed"]] == [0.3, 0.4] and low["seeds"] == 2
    assert [p["best"] for p in high["per_seed"]] == [0.9, 1.0]
    assert low["best_mean"] == pytest.approx(0.35) and high["best_mean"] == pytest.approx(0.95)
    assert low["sweep_values"] == {"policy.lambda_clock": 0.01}
    assert low["policy_settings"]["lambda_clock"] == 0.01 and high["policy_settings"]["lambda_clock"] == 1.0
    assert results.sweep_groups(cfg) == [({"policy.lambda_clock": 0.01}, [0, 1]), ({"policy.lambda_clock": 1.0}, [2, 3])]
    # an unswept run is one cell, as before
    cfg["train"].update(sweep=[], seeds=4)
    (run / "config.json").write_text(json.dumps(cfg))
    (one,) = results.cells_from_run(run, method="secd-D")
    assert one["seeds"] == 4 and "sweep_values" not in one


def test_a_condition_row_says_which_condition_and_delay_it_was_evaluated_under():
    """The README's rows of a grid condition (a cell's best.npz under the paper's latencies) had an
    empty settings column, indistinguishable from a training row of the same method."""
    per_seed = [{"best": 0.25, "final_five_mean": 0.25}]
    cond = {"task": "conveyor_cup", "method": "dp-ddim16", "seeds": 1, "episodes": 1000, "steps": 5000, "per_seed": per_seed,
            "eval": {"inference_delay": 6, "condition": "paper_robot", "latency": {"latency_ms": 252.0},
                     "overrides": ["eval.latency_model=paper_robot", "task.env.belt_speed=0.1"],
                     "env": [["belt_speed", 0.1], ["gap_min", 0.3]]}}  # the cell's whole env: not repeated
    train = dict(cond, eval={"inference_delay": 0}, data={"episodes": 1000})
    doc = {"name": "x", "device": "dev", "commit": "abc", "cells": [train, cond], "_path": "x.json"}
    table = results.markdown_table([doc])
    assert "| dp-ddim16 | 1000 demos | 0.250" in table
    assert "| dp-ddim16 | eval paper_robot: delay 6 (252 ms), task.env.belt_speed=0.1 | 0.250" in table


def test_a_cell_carries_the_clock_profile_of_each_seeds_best_evaluation(tmp_path):
    run = _fake_run(tmp_path, [[0.2, 0.9, 0.7]])
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    for r in rows:
        if r["kind"] == "eval":
            r["per_seed"][0]["clock_profile"] = {"median": [0.0, r["step"] / 1000, 1.0], "chunks": 3}
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    cell = results.cell_from_run(run, method="secd-D")
    assert cell["per_seed"][0]["best_clock_profile"]["median"] == [0.0, 0.2, 1.0]  # step 200's, the best
    (tmp_path / "b").mkdir()
    assert "best_clock_profile" not in results.cell_from_run(_fake_run(tmp_path / "b", [[0.5, 0.5, 0.5]]))["per_seed"][0]
