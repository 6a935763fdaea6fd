"""Neighbour positives for the drifting-trained SECD variants (losses.neighbor_positives, SECDConfig.positives).

Unit tests: P = 1 'neighbors' is 'paired' exactly; the paired chunk is column 0 with weight 1 and the
others are the nearest observations' chunks with the kernel exp(-d / (T dbar)); shapes; bad input.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import losses, toy
from secd_jax.policies import NetworkConfig, SECDConfig, secd

NET = NetworkConfig(down_dims=(8,), embed_dim=8, n_groups=4)
OBS = {"state": (2,)}


def test_neighbor_positives_self_first_nearest_next_and_kernel():
    f = jnp.array([[0.0], [0.1], [0.3], [1.0], [1.05]])
    chunks = jnp.arange(5, dtype=jnp.float32)[:, None, None] * jnp.ones((5, 4, 2))  # chunk b is filled with b
    pos, w, idx = losses.neighbor_positives(f, chunks, 3, 0.5)
    assert pos.shape == (5, 3, 4, 2) and w.shape == (5, 3) and idx.shape == (5, 3)
    np.testing.assert_array_equal(idx[:, 0], np.arange(5))  # the paired chunk first
    np.testing.assert_array_equal(idx, [[0, 1, 2], [1, 0, 2], [2, 1, 0], [3, 4, 2], [4, 3, 2]])
    np.testing.assert_array_equal(pos[:, :, 0, 0], np.asarray(idx, np.float32))
    d = np.abs(np.asarray(f)[np.asarray(idx[:, 1:])][..., 0] - np.asarray(f))  # [B, P-1]
    expected = np.exp(-d / (0.5 * d.mean()))
    np.testing.assert_allclose(w[:, 0], 1.0)
    np.testing.assert_allclose(w[:, 1:], expected, rtol=1e-5)


def test_neighbor_positives_p1_and_identical_observations():
    chunks = jax.random.normal(jax.random.PRNGKey(0), (4, 3, 2))
    pos, w, idx = losses.neighbor_positives(jnp.zeros((4, 2)), chunks, 1, 1.0)
    np.testing.assert_array_equal(pos[:, 0], chunks)
    np.testing.assert_array_equal(w, np.ones((4, 1)))
    # all observations equal: distance 0 everywhere, every weight 1, self still column 0
    pos, w, idx = losses.neighbor_positives(jnp.zeros((4, 2)), chunks, 4, 1.0)
    np.testing.assert_array_equal(w, np.ones((4, 4)))
    np.testing.assert_array_equal(idx[:, 0], np.arange(4))
    assert all(sorted(np.asarray(r)) == [0, 1, 2, 3] for r in idx)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(features=jnp.zeros((4, 2)), num_positives=5, temperature=1.0), r"num_positives must lie in \[1, batch size 4\]"),
        (dict(features=jnp.zeros((4, 2)), num_positives=0, temperature=1.0), "num_positives"),
        (dict(features=jnp.zeros((4, 2)), num_positives=2, temperature=0.0), "temperature must be > 0"),
        (dict(features=jnp.zeros((3, 2)), num_positives=2, temperature=1.0), r"features must have shape \[B, F\]"),
    ],
)
def test_neighbor_positives_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        losses.neighbor_positives(chunks=jnp.zeros((4, 3, 2)), **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(positives="nearest"), "positives must be one of"),
        (dict(num_positives=4), "needs positives='neighbors'"),
        (dict(positives="neighbors", num_positives=0), "num_positives"),
        (dict(positives="neighbors", positive_temperature=0.0), "positive_temperature"),
        (dict(positives="neighbors", positive_temperature=-1.0), "positive_temperature"),
        (dict(positives="neighbors", positive_space="latent"), "positive_space must be one of"),
        (dict(positives="neighbors", neighbor_source="episode"), "neighbor_source must be one of"),
        (dict(positives="neighbors", neighbor_source="dataset", positive_space="embedding"), "needs positive_space='obs'"),
    ],
)
def test_config_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SECDConfig(**kwargs)


def _loss_and_grad(cfg, batch):
    policy = secd.make(cfg, OBS, 2)
    params = policy.init(jax.random.PRNGKey(0))
    (loss, metrics), grads = jax.jit(jax.value_and_grad(policy.loss_fn, has_aux=True))(params, batch, jax.random.PRNGKey(1))
    return loss, metrics, grads


@pytest.mark.parametrize("variant", ["D", "A"])
def test_p1_neighbors_equals_paired(variant):
    """P = 1 'neighbors' is 'paired' bit for bit: same loss, metrics and gradients."""
    batch = toy.sample(jax.random.PRNGKey(2), 8)
    batch = {"obs": batch["obs"], "actions": batch["actions"]}
    base = SECDConfig(variant=variant, num_candidates=4, network=NET, horizon=16)
    ref = _loss_and_grad(base, batch)
    for space in ("obs", "embedding"):
        got = _loss_and_grad(dataclasses.replace(base, positives="neighbors", num_positives=1, positive_space=space), batch)
        assert float(got[0]) == float(ref[0])
        for a, b in zip(jax.tree.leaves(got[2]), jax.tree.leaves(ref[2])):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("space", ["obs", "embedding"])
def test_neighbors_change_the_loss_and_stay_finite(space):
    batch = toy.sample(jax.random.PRNGKey(3), 8)
    batch = {"obs": batch["obs"], "actions": batch["actions"]}
    base = SECDConfig(variant="D", num_candidates=4, network=NET)
    ref = _loss_and_grad(base, batch)
    loss, metrics, grads = _loss_and_grad(
        dataclasses.replace(base, positives="neighbors", num_positives=4, positive_space=space), batch)
    assert np.isfinite(float(loss)) and all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
    assert float(loss) != float(ref[0])
    assert 0.0 < float(metrics["positive_weight_mean"]) <= 1.0


def test_num_positives_larger_than_the_batch_is_refused():
    batch = toy.sample(jax.random.PRNGKey(3), 4)
    cfg = SECDConfig(variant="D", num_candidates=2, network=NET, positives="neighbors", num_positives=8)
    policy = secd.make(cfg, OBS, 2)
    with pytest.raises(ValueError, match=r"num_positives must lie in \[1, batch size 4\]"):
        policy.loss_fn(policy.init(jax.random.PRNGKey(0)), {"obs": batch["obs"], "actions": batch["actions"]},
                       jax.random.PRNGKey(1))


def test_secd_objective_positives_shape_is_checked():
    actions = jnp.zeros((2, 3, 4, 2))
    with pytest.raises(ValueError, match=r"positives must have shape \[B, P, H, Da\]"):
        losses.secd_objective(actions, jnp.zeros((2, 4, 2)), positives=jnp.zeros((2, 3, 5, 2)), lambda_curve=0.0)


def test_three_mode_generator():
    """The three-mode toy: mode weights 0.5/0.3/0.2, chunks equal to their mode's path, the path set moving
    smoothly with the observation, and nearest_mode recovering the mode of an expert chunk."""
    b = toy.sample_three_modes(jax.random.PRNGKey(0), 20000)
    assert b["obs"].shape == (20000, 2, 2) and b["actions"].shape == (20000, 16, 2) and b["p"].shape == (20000, 2)
    freq = np.bincount(np.asarray(b["mode"]), minlength=3) / 20000
    np.testing.assert_allclose(freq, toy.THREE_MODE_WEIGHTS, atol=0.015)
    chunks = toy.three_mode_chunks(b["p"])
    mode, rmse = toy.nearest_mode(b["actions"], chunks)
    np.testing.assert_array_equal(mode, b["mode"])
    np.testing.assert_allclose(rmse, 0.0, atol=1e-6)
    # endpoints (-1, 0) -> (1, 0); the straight mode has lateral offset 0.3 p1 * sin
    np.testing.assert_allclose(chunks[:, :, 0], np.broadcast_to([-1.0, 0.0], (20000, 3, 2)), atol=1e-6)
    np.testing.assert_allclose(chunks[:, :, -1], np.broadcast_to([1.0, 0.0], (20000, 3, 2)), atol=1e-6)
    # modes stay apart (adjacent RMSE >= 0.3) and move smoothly (Lipschitz in the observation)
    sep = np.sqrt(np.mean((np.asarray(chunks[:, 1:]) - np.asarray(chunks[:, :-1])) ** 2, axis=(-2, -1)))
    assert sep.min() >= 0.3
    p = jnp.array([[0.2, -0.3]])
    step = 1e-3
    moved = toy.three_mode_chunks(p + step) - toy.three_mode_chunks(p)
    assert float(jnp.max(jnp.abs(moved))) < 10 * step


# ------------------------------------------------------------------ training-set neighbour index
def test_indexed_positives_use_the_one_kernel():
    """The index's positives: the paired chunk first (weight 1), then the gathered neighbours, weighted
    by the same kernel as batch neighbours at the same distances."""
    chunks = jnp.arange(5, dtype=jnp.float32)[:, None, None] * jnp.ones((5, 4, 2))
    f = jnp.array([[0.0], [0.1], [0.3], [1.0], [1.05]])
    pos_b, w_b, idx = losses.neighbor_positives(f, chunks, 3, 0.5)
    dist = jnp.abs(f[idx[:, 1:], 0] - f)  # [B, P-1]
    pos_i, w_i = losses.indexed_positives(chunks, chunks[idx[:, 1:]], dist, 0.5)
    np.testing.assert_array_equal(pos_i, pos_b)
    np.testing.assert_allclose(w_i, w_b, rtol=1e-4)  # the batch search's distances come from an expansion
    with pytest.raises(ValueError, match=r"neighbor_chunks must have shape \[B, P-1, H, Da\]"):
        losses.indexed_positives(chunks, jnp.zeros((5, 2, 3, 2)), dist, 0.5)
    with pytest.raises(ValueError, match=r"neighbor_distance must have shape \[B, P-1\]"):
        losses.indexed_positives(chunks, chunks[idx[:, 1:]], dist[:, :1], 0.5)


def test_dataset_neighbors_loss_is_the_objective_on_the_gathered_positives():
    cfg = SECDConfig(variant="D", num_candidates=4, network=NET, positives="neighbors", num_positives=3,
                     neighbor_source="dataset", positive_temperature=0.7)
    assert cfg.dataset_neighbors == 2 and SECDConfig().dataset_neighbors == 0
    assert "neighbor_source" in SECDConfig().unused_fields() and "neighbor_source" not in cfg.unused_fields()
    policy = secd.make(cfg, OBS, 2)
    assert policy.dataset_neighbors == 2
    params = policy.init(jax.random.PRNGKey(0))
    b = toy.sample(jax.random.PRNGKey(4), 6)
    nbr = toy.sample(jax.random.PRNGKey(5), 12)["actions"].reshape(6, 2, 16, 2)
    dist = jax.random.uniform(jax.random.PRNGKey(6), (6, 2))
    batch = {"obs": b["obs"], "actions": b["actions"], "neighbor_actions": nbr, "neighbor_distance": dist}
    loss, metrics = policy.loss_fn(params, batch, jax.random.PRNGKey(1))
    # the same network output scored against the explicitly built positives
    ref_cfg = dataclasses.replace(cfg, positives="paired", num_positives=1, neighbor_source="batch")
    paired = secd.make(ref_cfg, OBS, 2)
    z = jax.random.normal(jax.random.PRNGKey(1), (6, 4, 16, 2))
    out = paired.generate(params, b["obs"], z)
    pos, w = losses.indexed_positives(b["actions"], nbr, dist, 0.7)
    ref, _ = losses.secd_objective(out["actions"], b["actions"], coeffs=out["coeffs"], phi=out["phi"],
                                   positives=pos, positive_weights=w)
    np.testing.assert_allclose(float(loss), float(ref), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["positive_weight_mean"]), float(jnp.mean(w[:, 1:])), rtol=1e-6)
    with pytest.raises(ValueError, match="build_neighbor_index"):
        policy.loss_fn(params, {"obs": b["obs"], "actions": b["actions"]}, jax.random.PRNGKey(1))
