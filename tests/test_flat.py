"""secd_jax.flat and TrainConfig.flat_update: the parameter tree as a few flat buffers is the same
training arithmetic (equal to float rounding), with far fewer update operations in the compiled step."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_walk_dataset

from secd_jax import data as data_lib
from secd_jax import flat, optim, train
from secd_jax.policies import NetworkConfig, secd

NET = NetworkConfig(down_dims=(8, 16), embed_dim=8, n_groups=4)


def _tree(key=0):
    k = jax.random.split(jax.random.PRNGKey(key), 4)
    return {"encoder": {"w": jax.random.normal(k[0], (3, 4)), "bias": jax.random.normal(k[1], (4,))},
            "unet": {"w": jax.random.normal(k[2], (2, 3, 5)), "norm": {"scale": jax.random.normal(k[3], (5,))}}}


def test_layout_groups_by_lr_and_decay_and_round_trips_exactly():
    params = _tree()
    cfg = optim.AdamWConfig(lr=1e-3, lr_groups={"encoder": 1e-5}, no_decay=("bias", "*norm*"))
    layout = flat.layout_of(params, cfg)
    got = {(g.lr, g.decays): g.size for g in layout.groups}
    # encoder/w: (1e-5, decay) 12; encoder/bias: (1e-5, no) 4; unet/w: (1e-3, decay) 30; unet/norm/scale: (1e-3, no) 5
    assert got == {(1e-5, True): 12, (1e-5, False): 4, (1e-3, True): 30, (1e-3, False): 5}
    buffers = layout.flatten(params)
    assert sorted(b.shape[0] for b in buffers.values()) == [4, 5, 12, 30]
    back = layout.unflatten(buffers)
    assert jax.tree.structure(back) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # under jit too (the trainer traces it)
    back = jax.jit(lambda t: layout.unflatten(layout.flatten(t)))(params)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # without a config: one buffer per dtype
    assert len(flat.layout_of(params).groups) == 1


def test_layout_refuses_what_it_cannot_hold():
    with pytest.raises(ValueError, match="empty"):
        flat.layout_of({})
    with pytest.raises(ValueError, match="int32"):
        flat.layout_of({"a": jnp.zeros(3), "n": jnp.zeros(2, jnp.int32)})
    layout = flat.layout_of(_tree())
    with pytest.raises(ValueError, match="shape"):
        layout.flatten(jax.tree.map(lambda x: jnp.zeros(x.shape + (1,)), _tree()))
    with pytest.raises(ValueError, match="groups"):
        layout.unflatten({"other": jnp.zeros(51)})


@pytest.mark.parametrize("clip", [None, 0.5])
def test_flat_adamw_is_the_tree_update(clip):
    params, grads = _tree(0), _tree(1)
    cfg = optim.AdamWConfig(lr=1e-2, weight_decay=0.1, clip_norm=clip, lr_groups={"encoder": 1e-3}, no_decay=("bias",))
    layout = flat.layout_of(params, cfg)
    flat_cfg = dataclasses.replace(cfg, lr_groups=(), no_decay=())
    p, s = params, optim.init(params)
    fp = layout.flatten(params)
    fs = optim.OptState(count=jnp.zeros((), jnp.int32), mu=layout.flatten(s.mu), nu=layout.flatten(s.nu))
    for i in range(4):
        g = jax.tree.map(lambda x: x * (i + 1.0), grads)
        p, s, info = optim.update(g, s, p, cfg, 0.7)
        fp, fs, finfo = optim.update(layout.flatten(g), fs, fp, flat_cfg, 0.7,
                                     decay_mask=layout.decays(), learning_rates=layout.learning_rates())
        np.testing.assert_allclose(float(finfo["grad_norm"]), float(info["grad_norm"]), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(layout.unflatten(fp)), jax.tree.leaves(p)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    for a, b in zip(jax.tree.leaves(layout.unflatten(fs.nu)), jax.tree.leaves(s.nu)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    # the groups' rates matter: a flat update that ignored them would be the default lr everywhere
    wrong, _, _ = optim.update(layout.flatten(grads), optim.init(layout.flatten(params)), layout.flatten(params),
                               flat_cfg, 0.7)
    assert not np.allclose(np.asarray(layout.unflatten(wrong)["encoder"]["w"]),
                           np.asarray(optim.update(grads, optim.init(params), params, cfg, 0.7)[0]["encoder"]["w"]))


def test_learning_rates_override_is_checked():
    params = _tree()
    with pytest.raises(ValueError, match="both given"):
        optim.update(params, optim.init(params), params, optim.AdamWConfig(lr_groups={"encoder": 1e-5}), 1.0,
                     learning_rates=jax.tree.map(lambda _: 1e-3, params))
    with pytest.raises(ValueError, match="learning_rates"):
        optim.update(params, optim.init(params), params, optim.AdamWConfig(), 1.0, learning_rates={"a": 1e-3})
    with pytest.raises(ValueError, match="flat_update"):
        train.TrainConfig(flat_update="yes")


def _setup(flat_update):
    ds = random_walk_dataset()
    pol = secd.make(secd.SECDConfig(variant="D", network=NET, horizon=8, num_candidates=4), {"state": (5,)}, 3)
    tcfg = train.TrainConfig(steps=100, batch_size=6, steps_per_iter=3, warmup=2, seeds=2, flat_update=flat_update,
                             weight_decay=1e-2)
    sampler = lambda d, k: data_lib.sample_batch(d, k, tcfg.batch_size, horizon=8, n_obs_steps=2)
    return pol, tcfg, ds, sampler


@pytest.mark.slow
def test_flat_update_trains_as_the_tree_update_and_returns_the_tree():
    """Two seeds, two iterations of 3 steps: every parameter, moment, EMA entry and metric agrees."""
    runs = {}
    for flag in (False, True):
        pol, tcfg, ds, sampler = _setup(flag)
        state = train.init_states(pol, tcfg, jax.random.PRNGKey(3))
        it = train.make_seeded_iteration(pol, tcfg, sampler)
        for _ in range(2):
            state, metrics = it(state, ds)
        runs[flag] = (state, metrics)
    (tree, tm), (flt, fm) = runs[False], runs[True]
    assert jax.tree.structure(flt) == jax.tree.structure(tree)  # checkpoints see the same state
    np.testing.assert_array_equal(np.asarray(flt.step), np.asarray(tree.step))
    np.testing.assert_allclose(np.asarray(fm["loss"]), np.asarray(tm["loss"]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fm["grad_norm"]), np.asarray(tm["grad_norm"]), rtol=1e-5)
    # AdamW normalises each step, so a near-zero gradient's rounding may move an entry by up to a step's
    # lr (<= 1e-4 here): 1e-5 absolute is a tenth of it
    for name in ("params", "ema"):
        for a, b in zip(jax.tree.leaves(getattr(flt, name)), jax.tree.leaves(getattr(tree, name))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    for a, b in zip(jax.tree.leaves(flt.opt.mu), jax.tree.leaves(tree.opt.mu)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-6)


def _fusions(compiled_text: str) -> int:
    return len(re.findall(r"= [^=]*? fusion\(", compiled_text))


def _guarded_update(layout):
    """The step's update half as `train.make_step` does it: finite guard, AdamW, EMA, keep-or-revert."""
    from secd_jax import ema as ema_lib

    pol, tcfg, _, _ = _setup(False)
    adamw = tcfg.adamw()
    kw = {}
    if layout is not None:
        kw = {"decay_mask": layout.decays(), "learning_rates": layout.learning_rates()}
        adamw = dataclasses.replace(adamw, lr_groups=(), no_decay=())

    def update(st, grads):
        grads = grads if layout is None else layout.flatten(grads)
        finite = train._all_finite(grads)
        p, o, _ = optim.update(grads, st.opt, st.params, adamw, 0.5, **kw)
        e = ema_lib.update(st.ema, p, tcfg.ema())
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
        return keep(p, st.params), keep(o, st.opt), keep(e, st.ema)

    return pol, tcfg, update


def test_the_flat_update_is_a_few_fusions_not_several_per_leaf():
    """The structural claim behind the option, counted in XLA's optimised HLO on this CPU: the guarded
    AdamW + EMA update of the test U-Net's ~100 leaves compiles to several fusions per leaf on the tree
    and to a few dozen on one flat group (the gradient's concatenation included)."""
    pol, tcfg, tree_update = _guarded_update(None)
    state = train.init_state(pol, tcfg, jax.random.PRNGKey(0))
    layout = flat.layout_of(state.params, tcfg.adamw())
    _, _, flat_update = _guarded_update(layout)
    leaves = len(jax.tree.leaves(state.params))
    tree_n = _fusions(jax.jit(tree_update).lower(state, state.params).compile().as_text())
    flat_n = _fusions(jax.jit(flat_update).lower(train.flat_state(layout, state), state.params).compile().as_text())
    assert len(layout.groups) == 1 and leaves > 50
    assert tree_n >= 3 * leaves and flat_n <= 40, (tree_n, flat_n, leaves)


@pytest.mark.slow
def test_flat_update_compiles_the_whole_iteration_to_fewer_fusions():
    """In the whole scanned iteration XLA fuses part of the tree update into the backward pass, and the
    flat path adds the slices that feed the network: fewer fusions still, by more than one per leaf."""
    counts = {}
    for flag in (False, True):
        pol, tcfg, ds, sampler = _setup(flag)
        tcfg = dataclasses.replace(tcfg, seeds=1)
        state = train.init_states(pol, tcfg, jax.random.PRNGKey(3))
        it = train.make_seeded_iteration(pol, tcfg, sampler)
        counts[flag] = _fusions(it.lower(state, ds).compile().as_text())
    leaves = len(jax.tree.leaves(train.init_state(pol, tcfg, jax.random.PRNGKey(0)).params))
    assert counts[True] < counts[False] - leaves, (counts, leaves)
