import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import drifting

G1_X = np.array([[[0, 0], [1, 0], [0, 1]], [[2, 2], [2.5, 1.5], [1, 3]]], np.float32)
G1_Y = np.array([[[1, 1]], [[0, 0]]], np.float32)

loss_and_info = jax.jit(drifting.drifting_loss)


def test_golden_g1():
    loss, info = loss_and_info(G1_X, G1_Y)
    np.testing.assert_allclose(info["scale"], 1.1514459, rtol=1e-4)
    np.testing.assert_allclose(info["sigma"], 0.8141952, rtol=1e-4)
    np.testing.assert_allclose(info["lambda_sq"], [0.03155495, 0.03151948, 0.03144038], rtol=1e-4)
    np.testing.assert_allclose(info["group_loss"], [17.871189, 0.0101914], rtol=1e-4)
    np.testing.assert_allclose(loss, 8.9406902, rtol=1e-4)
    np.testing.assert_allclose(
        info["drift"][0], [[0.343574, 0.343574], [5.334217, 5.004163], [5.004163, 5.334217]], rtol=1e-4
    )


def test_golden_g2_k1():
    loss, info = loss_and_info(G1_X[:, :1], G1_Y)
    np.testing.assert_allclose(info["scale"], 1.0607102, rtol=1e-4)
    np.testing.assert_allclose(info["group_loss"], [3.6, 14.4], rtol=1e-4)
    np.testing.assert_allclose(loss, 9.0, rtol=1e-4)
    np.testing.assert_allclose(info["drift"][0, 0], [1.8973666, 1.8973666], rtol=1e-4)
    np.testing.assert_allclose(info["drift"][1, 0], [-3.7947332, -3.7947332], rtol=1e-4)


def _random(key, b=4, k=8, p=1, d=12, n=0):
    kx, kp, kn = jax.random.split(key, 3)
    x = jax.random.normal(kx, (b, k, d))
    y = jax.random.normal(kp, (b, p, d)) + 0.5
    yn = jax.random.normal(kn, (b, n, d)) if n else None
    return x, y, yn


def test_loss_is_mean_v_squared_and_gradient_identity():
    x, y, _ = _random(jax.random.PRNGKey(0))
    loss, info = loss_and_info(x, y)
    v = info["drift"]
    np.testing.assert_allclose(loss, jnp.mean(v**2), rtol=1e-6)
    grad = jax.jit(jax.grad(lambda xx: drifting.drifting_loss(xx, y)[0]))(x)
    expected = -2 * v / (v.size * info["sigma"])
    rel = np.abs(grad - expected).max() / np.abs(expected).max()
    assert rel <= 1e-6


def test_bounds_and_unit_normalised_components():
    x, y, _ = _random(jax.random.PRNGKey(1))
    loss, info = loss_and_info(x, y)
    assert 0.0 <= float(loss) <= 9.0
    # each temperature's field has mean square exactly lambda^2, i.e. unit after normalisation
    field, _ = drifting.drift_field(x, y, temperatures=(0.05,))
    np.testing.assert_allclose(jnp.mean(field**2), 1.0, rtol=1e-5)


def test_k1_is_exactly_nine_and_points_at_the_positive():
    x, y, _ = _random(jax.random.PRNGKey(2), k=1)
    loss, info = loss_and_info(x, y)
    np.testing.assert_allclose(loss, 9.0, rtol=1e-6)
    diff = y - x
    np.testing.assert_allclose(info["drift"], 3 * diff / jnp.sqrt(jnp.mean(diff**2)), rtol=1e-4, atol=1e-5)


def test_translation_and_scale_invariance(x64):
    x, y, _ = _random(jax.random.PRNGKey(3))
    x, y = x.astype(jnp.float64), y.astype(jnp.float64)
    # The estimator computes in float32 by contract; compare fields in float64 inputs cast inside.
    v0 = drifting.drift_field(x, y)[0]
    shift = jnp.linspace(-3, 3, x.shape[-1])
    v_all = drifting.drift_field(x + shift, y + shift)[0]
    np.testing.assert_allclose(v_all, v0, atol=2e-3)
    group_shift = jnp.zeros((x.shape[0], 1, x.shape[-1])).at[1].set(5.0)
    v_group = drifting.drift_field(x + group_shift, y + group_shift)[0]
    np.testing.assert_allclose(v_group, v0, atol=2e-3)
    v_scaled = drifting.drift_field(2.5 * x, 2.5 * y)[0]
    np.testing.assert_allclose(v_scaled, v0, atol=2e-3)


def test_permutations():
    x, y, yn = _random(jax.random.PRNGKey(4), p=3, n=2)
    v0 = drifting.drift_field(x, y, yn)[0]
    perm = jnp.array([3, 0, 7, 1, 2, 6, 5, 4])
    np.testing.assert_allclose(drifting.drift_field(x[:, perm], y, yn)[0], v0[:, perm], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(drifting.drift_field(x, y[:, ::-1], yn[:, ::-1])[0], v0, rtol=1e-4, atol=1e-5)


def test_coefficients_sum_to_zero_per_row():
    # sum_t c_bit = 0 implies V is invariant to adding the same vector to x_bi and all targets;
    # check it directly by recomputing c with the module's constants.
    x, y, _ = _random(jax.random.PRNGKey(5))
    b, k, d = x.shape
    targets = jnp.concatenate([x, y], 1)
    dist = jnp.sqrt(jnp.maximum(jnp.sum((x[:, :, None] - targets[:, None]) ** 2, -1), 1e-8))
    scale = jnp.mean(dist)
    dn = dist / scale + 100.0 * jnp.eye(k, k + 1)[None]
    for tau in drifting.DEFAULT_TEMPERATURES:
        z = -dn / tau
        a = jnp.maximum(jnp.exp(0.5 * (jax.nn.log_softmax(z, -1) + jax.nn.log_softmax(z, -2))), 1e-3)
        sp = a[..., k:].sum(-1, keepdims=True)
        sn = a[..., :k].sum(-1, keepdims=True)
        c = jnp.concatenate([-a[..., :k] * sp, a[..., k:] * sn], -1)
        np.testing.assert_allclose(c.sum(-1), 0.0, atol=1e-6)


def test_zero_generated_weights_and_negatives_equal_positives_cancel():
    x, y, _ = _random(jax.random.PRNGKey(6), p=2)
    weights = {"gen": jnp.zeros(x.shape[:2])}
    field, _ = drifting.drift_field(x, y, y, weights=weights, temperatures=(0.05,))
    # lambda floor: the raw field is ~0, so compare before normalisation via the loss on a large scale
    raw_loss, info = drifting.drifting_loss(x, y, y, weights=weights)
    assert float(jnp.max(jnp.abs(info["lambda_sq"]))) <= 1e-7  # every V_tau vanished to the floor


def test_direction_points_to_positive_on_average():
    x, y, _ = _random(jax.random.PRNGKey(7), b=16)
    _, info = loss_and_info(x, y)
    v = info["drift"]
    diff = y - x
    cos = jnp.sum(v * diff, -1) / (jnp.linalg.norm(v, axis=-1) * jnp.linalg.norm(diff, axis=-1))
    assert float(jnp.mean(cos)) > 0


def test_lone_far_positive_gives_every_candidate_the_same_pull():
    """The behaviour behind SECD-D/A's mode collapse on the bimodal toy task (DRIFTING.md "behaviour to
    keep"): with P = 1 and candidates tight relative to their distance to the positive, every
    temperature's positive affinity sits on the 1e-3 floor, so V is (nearly) the same translation for
    all K candidates: no candidate is preferred and nothing splits the cluster toward two modes.
    Spread candidates instead get unequal pulls (the nearest one most), which is what selects modes."""
    key = jax.random.PRNGKey(3)
    k, d = 8, 32
    centre = jnp.zeros((1, 1, d))
    y_pos = jnp.full((1, 1, d), 1.0)
    tight = centre + 1e-3 * jax.random.normal(key, (1, k, d))
    v, _ = drifting.drift_field(tight, y_pos)
    v = np.asarray(v[0])
    mean = v.mean(0)
    assert np.max(np.linalg.norm(v - mean, axis=1)) < 5e-2 * np.linalg.norm(mean)
    cos = v @ np.ones(d) / (np.linalg.norm(v, axis=1) * np.sqrt(d))
    assert np.all(cos > 0.999)
    spread = centre + 0.5 * jax.random.normal(key, (1, k, d))
    vs = np.asarray(drifting.drift_field(spread, y_pos)[0][0])
    pull = np.sum(vs * (np.asarray(y_pos[0]) - np.asarray(spread[0])), axis=1)
    nearest = int(np.argmin(np.linalg.norm(np.asarray(spread[0]) - np.asarray(y_pos[0]), axis=1)))
    assert np.std(np.linalg.norm(vs, axis=1)) > 0.1 * np.mean(np.linalg.norm(vs, axis=1))
    assert pull[nearest] > np.median(pull)


def test_without_the_affinity_floor_the_nearest_candidate_is_pulled_most():
    """affinity_floor=0 (the paper's Algorithm 2) on a cluster 10x tighter than its distance to a lone
    positive: the candidate nearest the positive gets by far the largest pull (mode-seeking); with the
    default floor every candidate gets a large pull towards it (mean-seeking: nothing is left behind
    for another mode). Negative floors are refused."""
    key = jax.random.PRNGKey(3)
    k, d = 8, 32
    y_pos = jnp.full((1, 1, d), 1.0)
    cluster = 0.1 * jax.random.normal(key, (1, k, d))
    to_pos = np.asarray(y_pos[0] - cluster[0])
    nearest = int(np.argmin(np.linalg.norm(to_pos, axis=1)))
    pulls = {}
    for floor in (drifting.AFFINITY_FLOOR, 0.0):
        v = np.asarray(drifting.drift_field(cluster, y_pos, affinity_floor=floor)[0][0])
        pulls[floor] = np.sum(v * to_pos, axis=1) / np.linalg.norm(to_pos, axis=1)
    floored, free = pulls[drifting.AFFINITY_FLOOR], pulls[0.0]
    assert np.min(floored) > 0.3 * np.max(floored) > 0
    assert np.argmax(free) == nearest and free[nearest] > 1.5 * np.median(free)
    loss, _ = drifting.drifting_loss(cluster, y_pos, affinity_floor=0.0)
    assert np.isfinite(float(loss))
    with pytest.raises(ValueError, match="affinity_floor"):
        drifting.drifting_loss(cluster, y_pos, affinity_floor=-1e-3)


def test_per_timestep_variant():
    x = jax.random.normal(jax.random.PRNGKey(8), (3, 4, 5, 2))
    y = jax.random.normal(jax.random.PRNGKey(9), (3, 1, 5, 2))
    loss, info = drifting.drifting_loss(x, y, per_timestep=True)
    manual = [drifting.drifting_loss(x[:, :, h], y[:, :, h])[0] for h in range(5)]
    np.testing.assert_allclose(loss, np.mean(manual), rtol=1e-6)
    assert info["drift"].shape == x.shape
    v2 = drifting.drifting_loss(x[:, :, 2], y[:, :, 2])[1]["drift"]
    np.testing.assert_allclose(info["drift"][:, :, 2], v2, rtol=1e-5)


def test_axis_name_gives_global_statistics():
    """Sharding the batch over a mapped axis reproduces the single-device field exactly."""
    x, y, _ = _random(jax.random.PRNGKey(10), b=4)
    v_full = loss_and_info(x, y)[1]["drift"]
    fn = jax.vmap(lambda xs, ys: drifting.drifting_loss(xs, ys, axis_name="data")[1]["drift"], axis_name="data")
    v_shard = fn(x.reshape(2, 2, *x.shape[1:]), y.reshape(2, 2, *y.shape[1:])).reshape(v_full.shape)
    np.testing.assert_allclose(v_shard, v_full, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x=np.zeros((2, 3)), y_pos=np.zeros((2, 1, 3))), "x must have 3 dims"),
        (dict(x=np.zeros((2, 3, 4)), y_pos=np.zeros((3, 1, 4))), "y_pos must match x"),
        (dict(x=np.zeros((2, 3, 4)), y_pos=np.zeros((2, 1, 5))), "y_pos must match x"),
        (dict(x=np.zeros((2, 3, 4)), y_pos=np.zeros((2, 0, 4))), "P >= 1"),
        (dict(x=np.full((2, 3, 4), np.nan), y_pos=np.zeros((2, 1, 4))), "x must be finite"),
        (dict(x=np.zeros((2, 3, 4)), y_pos=np.zeros((2, 1, 4)), temperatures=(0.1, -1.0)), "temperatures"),
        (dict(x=np.zeros((2, 3, 4)), y_pos=np.zeros((2, 1, 4)), weights=np.ones((2, 3))), r"weights must have shape"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        drifting.drifting_loss(**kwargs)
