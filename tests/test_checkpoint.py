"""Checkpoints and resume: bit-for-bit continuation, SIGKILL during a write, config guards, seeds vmap."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import checkpoint, config as config_lib, toy, train
from secd_jax.policies import NetworkConfig, SECDConfig, secd

NET = NetworkConfig(down_dims=(8,), embed_dim=8, n_groups=4)  # one level: XLA:CPU compiles dominate here
POLICY = secd.make(SECDConfig(variant="D", num_candidates=2, network=NET), {"state": (2,)}, 2)
CFG = train.TrainConfig(steps=2000, batch_size=4, steps_per_iter=500, lr=1e-3, warmup=100, seeds=1)
SAMPLER = toy.sampler(4)


def _run(state, cfg=CFG, until=None):
    return train.fit(POLICY, cfg, None, SAMPLER, state, progress=False, until=until)


@pytest.fixture(scope="module")
def straight():
    return _run(train.init_states(POLICY, CFG, jax.random.PRNGKey(0)))


def _leaves_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resume_is_bit_for_bit(straight, tmp_path):
    """2k steps straight == 1k steps, checkpoint, 'crash', load from disk, 1k more steps."""
    first = _run(train.init_states(POLICY, CFG, jax.random.PRNGKey(0)), until=1000)
    checkpoint.save(tmp_path, 1000, {"state": first}, config={"train": {"steps": 2000}})
    del first
    template = {"state": train.init_states(POLICY, CFG, jax.random.PRNGKey(123))}
    restored, meta = checkpoint.load(checkpoint.latest(tmp_path), template)
    assert meta["step"] == 1000 and int(restored["state"].step[0]) == 1000
    resumed = _run(restored["state"])
    _leaves_equal(resumed, straight)


def test_two_seeds_in_one_program_equal_separate_runs():
    """The seeded program is jit(vmap(step)): seed 0 of a 2-seed run equals a separate 1-seed run.

    Few steps: the drifting field's sharp kernels amplify float reassociation (vmap batches the convs
    differently), so long runs agree statistically, not to float tolerance.
    """
    two = train.TrainConfig(**{**CFG.__dict__, "seeds": 2})
    step = train.make_step(POLICY, CFG)
    batches = [SAMPLER(None, jax.random.PRNGKey(100 + i)) for i in range(5)]
    seeded = jax.jit(jax.vmap(step, in_axes=(0, None)))
    single = jax.jit(step)
    both = train.init_states(POLICY, two, jax.random.PRNGKey(0))
    first = train.init_state(POLICY, CFG, jax.random.fold_in(jax.random.PRNGKey(0), 0))
    for b in batches:
        both, _ = seeded(both, b)
        first, _ = single(first, b)
    for a, b in zip(jax.tree_util.tree_leaves(both.ema.params), jax.tree_util.tree_leaves(first.ema.params)):
        np.testing.assert_allclose(np.asarray(a)[0], np.asarray(b), rtol=1e-4, atol=1e-5)
    # the second seed is a different run (its own parameters and key stream)
    diff = [float(jnp.abs(x[0] - x[1]).max()) for x in jax.tree_util.tree_leaves(both.params)]
    assert max(diff) > 0


def test_sigkill_during_checkpoint_write_keeps_previous(tmp_path):
    script = textwrap.dedent(
        f"""
        import os, signal, numpy as np
        from secd_jax import checkpoint
        checkpoint.save({str(tmp_path)!r}, 100, {{"w": np.arange(10.0)}}, config={{"a": 1}})
        real = np.savez
        def dying(fh, **arrays):
            fh.write(b"PK\\x03\\x04 half a zip")  # part of the new file reaches the disk...
            fh.flush(); os.fsync(fh.fileno())
            os.kill(os.getpid(), signal.SIGKILL)  # ...then the process dies mid-write
        np.savez = dying
        checkpoint.save({str(tmp_path)!r}, 200, {{"w": np.arange(10.0) + 1}}, config={{"a": 1}})
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -9, proc.stderr.decode()
    path = checkpoint.latest(tmp_path)
    assert path.name == "ckpt_00000100.npz"
    tree, meta = checkpoint.load(path)
    np.testing.assert_array_equal(tree["w"], np.arange(10.0))
    assert not (tmp_path / "ckpt_00000200.npz").exists()
    # the next save cleans the dead writer's temporary file
    checkpoint.save(tmp_path, 300, {"w": np.zeros(3)}, config={})
    assert not list(tmp_path.glob(".*.tmp-*"))


def test_keep_last_and_best(tmp_path):
    for step in range(1, 6):
        checkpoint.save(tmp_path, step, {"w": np.full(2, step)}, config={}, keep_last=2, is_best=step == 3)
    assert sorted(p.name for p in tmp_path.glob("ckpt_*.npz")) == ["ckpt_00000004.npz", "ckpt_00000005.npz"]
    best, meta = checkpoint.load(tmp_path / "best.npz")
    np.testing.assert_array_equal(best["w"], [3, 3])


def test_mismatched_checkpoint_is_refused(tmp_path):
    checkpoint.save(tmp_path, 1, {"w": np.zeros(3)}, config={})
    with pytest.raises(ValueError, match="has shape"):
        checkpoint.load(checkpoint.latest(tmp_path), {"w": np.zeros(4)})
    with pytest.raises(ValueError, match="missing"):
        checkpoint.load(checkpoint.latest(tmp_path), {"v": np.zeros(3)})
    (tmp_path / "ckpt_00000001.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="unreadable"):
        checkpoint.load(tmp_path / "ckpt_00000001.npz")


def test_config_differences_and_overrides():
    cfg = config_lib.preset("quickstart")
    new = config_lib.apply_overrides(cfg, ["policy.variant=B", "train.seeds=3", "policy.network.down_dims=[16, 32]", "run.eval_every=5"])
    assert new.policy.variant == "B" and new.train.seeds == 3 and new.policy.network.down_dims == (16, 32)
    a, b = config_lib.to_dict(cfg), config_lib.to_dict(new)
    diffs = checkpoint.config_differences({k: a[k] for k in config_lib.STATE_SECTIONS}, {k: b[k] for k in config_lib.STATE_SECTIONS})
    assert set(diffs) == {"policy.variant", "train.seeds", "policy.network.down_dims"}  # run.* does not matter
    assert config_lib.from_dict(json.loads(json.dumps(b))) == new
    with pytest.raises(ValueError, match="unknown config key 'policy.varient'"):
        config_lib.apply_overrides(cfg, ["policy.varient=B"])
    with pytest.raises(ValueError, match="train.seeds must be an integer"):
        config_lib.apply_overrides(cfg, ["train.seeds=two"])
    with pytest.raises(ValueError, match="variant must be one of"):
        config_lib.apply_overrides(cfg, ["policy.variant=Z"])


def test_best_shares_the_checkpoints_bytes_on_disk_and_outlives_its_pruning(tmp_path, monkeypatch):
    """best.npz was a byte copy: a 3-seed full-size run held ~3 GB twice whenever its newest checkpoint
    was its best, and a GPU grid of three such cells filled the 64 GB disk. Now it is a hard link;
    where links fail it is still a whole copy."""

    checkpoint.save(tmp_path, 1, {"w": np.arange(4.0)}, config={}, keep_last=1, is_best=True)
    ckpt, best = tmp_path / "ckpt_00000001.npz", tmp_path / "best.npz"
    assert os.stat(ckpt).st_ino == os.stat(best).st_ino and os.stat(best).st_nlink == 2
    checkpoint.save(tmp_path, 2, {"w": np.zeros(4)}, config={}, keep_last=1)  # prunes ckpt 1
    assert not ckpt.exists() and os.stat(best).st_nlink == 1
    np.testing.assert_array_equal(checkpoint.load(best)[0]["w"], np.arange(4.0))
    assert checkpoint.load(best)[1]["step"] == 1 and json.loads((tmp_path / "best.json").read_text())["source"] == ckpt.stem

    def no_links(src, dst):
        raise OSError("no hard links on this file system")

    # a writer killed between link and rename left its temporary name as a link to ckpt 2; the next
    # save with the same pid must not copy through it into ckpt 2
    os.link(tmp_path / "ckpt_00000002.npz", tmp_path / f".best.npz.tmp-{os.getpid()}")
    os.link(tmp_path / "ckpt_00000002.npz", tmp_path / "witness")  # ckpt 2's bytes, after its pruning too
    monkeypatch.setattr(os, "link", no_links)
    checkpoint.save(tmp_path, 3, {"w": np.full(4, 3.0)}, config={}, keep_last=1, is_best=True)
    assert os.stat(best).st_ino != os.stat(tmp_path / "ckpt_00000003.npz").st_ino
    np.testing.assert_array_equal(checkpoint.load(best)[0]["w"], np.full(4, 3.0))
    assert not list(tmp_path.glob(".*.tmp-*"))
    with np.load(tmp_path / "witness") as z:
        np.testing.assert_array_equal(z["w"], np.zeros(4))  # not overwritten with step 3's arrays
