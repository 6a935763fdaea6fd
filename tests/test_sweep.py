"""secd_jax.sweep: a member of a swept program (values x seeds in one vmap) IS the unswept run of its
values and seed, to float rounding; names and values the method cannot trace are refused."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_walk_dataset

from secd_jax import config as config_lib
from secd_jax import data as data_lib
from secd_jax import sweep, train
from secd_jax.policies import NetworkConfig, secd

NET = NetworkConfig(down_dims=(8, 16), embed_dim=8, n_groups=4)


def _setup(variant="D", **policy):
    ds = random_walk_dataset()
    pcfg = secd.SECDConfig(variant=variant, network=NET, horizon=8, num_candidates=4, **policy)
    tcfg = train.TrainConfig(steps=100, batch_size=6, steps_per_iter=3, warmup=2)
    cfg = config_lib.ExperimentConfig(policy=pcfg, train=tcfg)
    return cfg, ds


def _train(cfg, ds, seeds_index, hparams=None, sw=False):
    pol = secd.make(cfg.policy, {"state": (5,)}, 3)
    sampler = lambda d, k: data_lib.sample_batch(d, k, cfg.train.batch_size, horizon=8, n_obs_steps=2)
    state = train.init_states(pol, cfg.train, jax.random.PRNGKey(7), seeds_index)
    it = train.make_seeded_iteration(pol, cfg.train, sampler, swept=sw)
    for _ in range(2):
        state, metrics = it(state, ds, hparams) if sw else it(state, ds)
    return state, metrics


@pytest.mark.slow
def test_each_member_equals_the_unswept_run_of_its_values_and_seed():
    cfg, ds = _setup()
    sw = sweep.Sweep.parse({"policy.lambda_clock": [0.0, 0.5], "policy.temperatures": [(0.02, 0.05, 0.2), (0.1, 0.3, 1.0)],
                            "train.lr_scale": [0.5, 2.0]})
    pol = secd.make(cfg.policy, {"state": (5,)}, 3)
    hp, seed_index = sweep.member_hparams(sw, pol, seeds=2)
    assert sw.num_values == 8 and seed_index.tolist() == [0, 1] * 8
    assert hp["lambda_clock"].shape == (16,) and hp["temperatures"].shape == (16, 3) and hp["lr_scale"].shape == (16,)
    swept, metrics = _train(cfg, ds, seed_index, hp, sw=True)
    assert metrics["loss"].shape == (16, 3)
    members = sw.members(2)
    for m in (1, 6, 13):  # lambda_clock 0 (the term skipped statically in the unswept run) and 0.5
        one = sweep.member_config(sw, cfg, members[m])
        alone, alone_metrics = _train(one, ds, np.array([members[m]["seed"]]))
        np.testing.assert_allclose(np.asarray(swept.step[m]), np.asarray(alone.step[0]))
        np.testing.assert_allclose(np.asarray(metrics["loss"][m]), np.asarray(alone_metrics["loss"][0]), rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(metrics["lr"][m]), np.asarray(alone_metrics["lr"][0]), rtol=1e-6)
        # the logged terms too: a swept 0 weight logs 0 for its term, as the run that skips it does
        np.testing.assert_allclose(np.asarray(metrics["clock_loss"][m]), np.asarray(alone_metrics["clock_loss"][0]),
                                   rtol=2e-5, atol=1e-6)
        # AdamW normalises each update, so a near-zero gradient's rounding can move a parameter by up to
        # one step's lr (here <= 2e-4 x warm-up): 2e-5 absolute is a tenth of that, far below what a
        # wrong value of any swept field moves (the members below differ by far more)
        for a, b in zip(jax.tree.leaves(swept.params), jax.tree.leaves(alone.params)):
            np.testing.assert_allclose(np.asarray(a[m]), np.asarray(b[0]), rtol=1e-3, atol=2e-5)
    # the members differ: the swept values reach the loss and the optimiser
    assert not np.allclose(np.asarray(metrics["loss"][0]), np.asarray(metrics["loss"][2]))
    moved = lambda m, n: max(float(jnp.max(jnp.abs(a[m] - a[n]))) for a in jax.tree.leaves(swept.params))
    assert moved(0, 2) > 2e-4  # members 0 and 2: lr_scale 0.5 against 2.0, the same seed and other values: far beyond the tolerance above


def test_the_unswept_program_is_unchanged_by_the_hparams_argument():
    """loss_fn with no hparams and with the config's own values traced give the same loss."""
    cfg, ds = _setup()
    pol = secd.make(cfg.policy, {"state": (5,)}, 3)
    params = pol.init(jax.random.PRNGKey(0))
    batch = data_lib.sample_batch(ds, jax.random.PRNGKey(1), 6, horizon=8, n_obs_steps=2)
    key = jax.random.PRNGKey(2)
    plain, _ = jax.jit(pol.loss_fn)(params, batch, key)
    own = {h: jnp.asarray(getattr(cfg.policy, h), jnp.float32) for h in pol.hparams}
    traced, _ = jax.jit(pol.loss_fn)(params, batch, key, own)
    np.testing.assert_allclose(float(plain), float(traced), rtol=1e-5)


@pytest.mark.parametrize("spec, variant, match", [
    ({"policy.num_knots": [8, 16]}, "D", "traces only"),  # a static field: a grid axis
    ({"policy.lambda_clock": [0.1, 1.0]}, "A", "never reads"),  # A has no clock loss
    ({"policy.eta": [-1.0]}, "D", "eta"),
    ({"policy.temperatures": [(0.1, 0.2)]}, "D", "like the config's"),
    ({"train.lr_scale": [0.0]}, "D", "> 0"),
    ({"train.lr": [1e-4]}, "D", "train.lr_scale"),
    ({"policy.eta": []}, "D", "non-empty"),
    ({"policy.eta": [True]}, "D", "numbers"),  # a bool is not a value (it would train eta = 1)
    ({"policy.eta": ["0.1"]}, "D", "numbers"),
    ({"policy.temperatures": [(0.02, "0.05", 0.2)]}, "D", "numbers"),
    ({"train.lr_scale": [1e40]}, "D", "float32"),  # inf once traced: every parameter would go to inf
    ({"policy.eta": [1e-50]}, "D", "float32"),  # 0 once traced
])
def test_bad_sweeps_are_refused(spec, variant, match):
    cfg, _ = _setup(variant=variant)
    pol = secd.make(cfg.policy, {"state": (5,)}, 3)
    with pytest.raises(ValueError, match=match):
        sweep.member_hparams(sweep.Sweep.parse(spec), pol, seeds=1)


def test_a_sweep_no_combination_reads_is_refused_and_one_another_axis_switches_on_is_not():
    cfg, _ = _setup(lambda_clock=0.0, lambda_curve=0.0)  # D without alignment terms: eta is never read
    pol = secd.make(cfg.policy, {"state": (5,)}, 3)
    with pytest.raises(ValueError, match="in no value combination"):
        sweep.check(sweep.Sweep.parse({"policy.eta": [0.01, 0.1]}), pol)
    # a lambda_clock axis with a nonzero value makes eta matter in those combinations
    sweep.check(sweep.Sweep.parse({"policy.lambda_clock": [0.0, 0.5], "policy.eta": [0.01, 0.1]}), pol)
    cfg, _ = _setup(positives="neighbors", num_positives=1)  # the paired chunk alone: weight 1 at any T
    pol = secd.make(cfg.policy, {"state": (5,)}, 3)
    with pytest.raises(ValueError, match="in no value combination"):
        sweep.check(sweep.Sweep.parse({"policy.positive_temperature": [0.5, 2.0]}), pol)


def test_a_name_given_twice_is_refused_in_any_form():
    with pytest.raises(ValueError, match="given twice"):
        train.TrainConfig(sweep=(("policy.eta", (0.1,)), ("policy.eta", (0.2, 0.3))))
    with pytest.raises(ValueError, match="given twice"):
        sweep.Sweep.parse([("train.lr_scale", [1.0]), ("train.lr_scale", [2.0])])
    assert train.TrainConfig(sweep={"policy.eta": [0.1, 0.2]}).sweep == (("policy.eta", (0.1, 0.2)),)


def test_a_value_given_twice_in_an_axis_is_refused():
    with pytest.raises(ValueError, match=r"'policy.eta' repeats value\(s\) 0.1"):
        sweep.Sweep.parse({"policy.eta": [0.1, 0.2, 0.1]})
    with pytest.raises(ValueError, match="repeats value"):  # tuple values compare whole
        sweep.Sweep.parse({"policy.temperatures": [[0.02, 0.05, 0.2], (0.02, 0.05, 0.2)]})
    sweep.Sweep.parse({"policy.temperatures": [(0.02, 0.05, 0.2), (0.05, 0.02, 0.2)]})  # an order is a value


def test_families_without_traced_fields_refuse_policy_axes_and_take_lr_scale():
    from secd_jax.policies import registry

    cfg = registry.replace_backbone(registry.default_config("dp"), network=NET, horizon=8) \
        if hasattr(registry, "replace_backbone") else registry.default_config("dp")
    pol = registry.make_policy("dp", cfg, {"state": (5,)}, 3)
    assert pol.hparams == ()
    with pytest.raises(ValueError, match="traces only"):
        sweep.check(sweep.Sweep.parse({"policy.num_train_timesteps": [10]}), pol)
    hp, _ = sweep.member_hparams(sweep.Sweep.parse({"train.lr_scale": [0.5, 1.0]}), pol, seeds=1)
    assert set(hp) == {"lr_scale"}


def test_member_config_folds_lr_scale_into_every_learning_rate():
    cfg, _ = _setup()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, encoder_lr=1e-5, lr_groups={"heads": 2e-4}))
    sw = sweep.Sweep.parse({"train.lr_scale": [3.0], "policy.eta": [0.01]})
    one = sweep.member_config(sw, cfg, sw.members(1)[0])
    assert one.train.lr == pytest.approx(3e-4) and one.train.encoder_lr == pytest.approx(3e-5)
    assert dict(one.train.lr_groups) == {"heads": pytest.approx(6e-4)} and one.policy.eta == 0.01


def test_a_swept_teacher_checkpoint_is_refused(tmp_path):
    """A student distils one model: a teacher run of train.sweep (M members, member 0 one value among
    them) would be taken silently as its first value."""
    from secd_jax import checkpoint, config as config_lib, experiment

    teacher = config_lib.from_preset("quickstart", ["policy_name=dp", 'train.sweep={"train.lr_scale": [0.5, 2.0]}'])
    path = checkpoint.save(tmp_path / "teacher", 1, {"x": np.zeros(2, np.float32)}, config=config_lib.to_dict(teacher))
    student = config_lib.from_preset("quickstart", ["policy_name=onedp", f"teacher_checkpoint={path}"])
    with pytest.raises(ValueError, match="is a sweep of 2 models"):
        experiment.load_teacher(student, {"state": (5,)}, 3)


def test_member_of_gives_a_members_values_seed_and_config():
    """What `secd diagnose --seed-index m` reads a swept run's settings from (eta of the member, not of
    the base config: its alignment targets depend on it)."""
    cfg, _ = _setup()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seeds=2, sweep={"policy.eta": [0.01, 0.3]}))
    info, one = sweep.member_of(cfg, 3)  # value-major: (eta 0.3, seed 1)
    assert info == {"values": {"policy.eta": 0.3}, "seed": 1} and one.policy.eta == 0.3
    assert sweep.member_of(cfg, 0)[1].policy.eta == 0.01
    with pytest.raises(ValueError, match=r"\[0, 3\]"):
        sweep.member_of(cfg, 4)
