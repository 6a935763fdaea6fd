"""The device dataset and the jittable window sampler vs a NumPy host reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax.data.episodes import EpisodeStore
from secd_jax.data.sampler import (
    epoch_window_ids,
    gather_batch,
    normalize_dataset,
    sample_batch,
    sample_indices,
    to_device,
)
from secd_jax.data.windows import build_window_table

# One compiled sampler shared by the tests (static: batch size, offset bound, action start).
_sample_jit = jax.jit(sample_batch, static_argnames=("batch_size", "max_offset", "action_start"))
_indices_jit = jax.jit(sample_indices, static_argnames=("batch_size", "max_offset"))

LENGTHS = [8, 12, 3, 30, 9, 17]  # 3 < 8 frames: no window, as in DP


@pytest.fixture(scope="module")
def store():
    rng = np.random.default_rng(0)
    n = sum(LENGTHS)
    # Frame-number-coded data makes every gathered value traceable to its frame.
    frame = np.arange(n, dtype=np.float64)[:, None]
    return EpisodeStore(
        obs={"pos": frame + rng.normal(size=(n, 3)) * 1e-3,
             "object": -frame + np.zeros((n, 2)),
             "cam": (np.arange(n) % 251).astype(np.uint8)[:, None, None, None] * np.ones((1, 4, 4, 3), np.uint8)},
        actions=np.concatenate([frame, 2 * frame], axis=1),
        episode_ends=np.cumsum(LENGTHS),
        obs_keys=("pos", "cam", "object"),
    )


@pytest.fixture(scope="module")
def dataset(store):
    # "object" stays with the images; "pos" (proprioception) shifts with the actions.
    return to_device(store, horizon=16, n_obs_steps=2, n_action_steps=8, stay_keys=("cam", "object"))


def _host_batch(store, window_ids, offsets, n_obs=2, horizon=16, action_start=0):
    """NumPy reference: the frame rule of sampler.py applied with the host window table."""
    table = build_window_table(store.episode_ends, horizon, n_obs, 8)
    s, lo, hi = table.start[window_ids], table.lo[window_ids], table.hi[window_ids]
    t_obs, t_act = np.arange(n_obs), np.arange(horizon)
    stay = np.clip(s[:, None] + t_obs, lo[:, None], hi[:, None])
    shift = np.clip((s + offsets)[:, None] + t_obs, lo[:, None], hi[:, None])
    act = np.clip((s + offsets + action_start)[:, None] + t_act, lo[:, None], hi[:, None])
    obs = np.concatenate([store.obs["pos"][shift], store.obs["object"][stay]], axis=-1).astype(np.float32)
    return {"obs": obs, "actions": store.actions[act].astype(np.float32), "images": {"cam": store.obs["cam"][stay]}}


@pytest.mark.parametrize("max_offset", [0, 4])
def test_sample_batch_jit_equals_eager_and_host_reference(store, dataset, max_offset):
    key = jax.random.key(7)
    eager = sample_batch(dataset, key, 64, max_offset=max_offset)
    jitted = _sample_jit(dataset, key, batch_size=64, max_offset=max_offset)
    assert jax.tree.structure(eager) == jax.tree.structure(jitted)
    jax.tree.map(np.testing.assert_array_equal, eager, jitted)
    assert eager["obs"].shape == (64, 2, 5) and eager["actions"].shape == (64, 16, 2)
    assert eager["images"]["cam"].shape == (64, 2, 4, 4, 3) and eager["images"]["cam"].dtype == jnp.uint8
    ids, offsets = _indices_jit(dataset, key, batch_size=64, max_offset=max_offset)
    want = _host_batch(store, np.asarray(ids), np.asarray(offsets))
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(jitted), want)


def test_no_offset_windows_are_dp_windows(store, dataset):
    # With max_offset 0 obs are the first n_obs frames of the window and actions the whole window.
    key = jax.random.key(1)
    ids, offsets = _indices_jit(dataset, key, batch_size=32)
    assert not np.asarray(offsets).any()
    batch = _sample_jit(dataset, key, batch_size=32)
    acts = np.asarray(batch["actions"])[..., 0]  # frame numbers
    np.testing.assert_array_equal(np.asarray(batch["obs"])[..., 0].round(), acts[:, :2])
    np.testing.assert_array_equal(np.asarray(batch["obs"])[..., 3], -acts[:, :2])
    ends = np.cumsum(LENGTHS)
    ep = np.searchsorted(ends, acts, side="right")
    assert np.all(ep == ep[:, :1])  # one episode per window
    assert not np.any(ep == 2)      # the 3-frame episode has no window
    steps = np.diff(acts, axis=1)
    assert np.all((steps == 0) | (steps == 1))  # consecutive frames, repeated only at the edges


def test_temporal_offset_bounds_and_stay_keys(store, dataset):
    ids, offsets = _indices_jit(dataset, jax.random.key(3), batch_size=4096, max_offset=4)
    ids, offsets = np.asarray(ids), np.asarray(offsets)
    room = np.asarray(dataset.window_room)[ids]
    assert np.all(offsets >= 0) and np.all(offsets <= np.minimum(room, 4))
    for o in range(5):  # uniform over the allowed range: every value occurs where room >= 4
        assert np.mean(offsets[room >= 4] == o) == pytest.approx(0.2, abs=0.04)
    assert np.all(offsets[room == 0] == 0)
    batch = jax.device_get(_sample_jit(dataset, jax.random.key(3), batch_size=4096, max_offset=4))
    pos, obj = batch["obs"][..., 0].round(), -batch["obs"][..., 3]
    cam = batch["images"]["cam"][:, :, 0, 0, 0]
    # Staying keys keep the unshifted window; proprioception and actions share the shifted one.
    np.testing.assert_array_equal(cam, (obj % 251).astype(np.uint8))
    np.testing.assert_array_equal(pos, batch["actions"][:, :2, 0])
    table = build_window_table(store.episode_ends, 16, 2, 8)
    np.testing.assert_array_equal(obj[:, 0], np.clip(table.start[ids], table.lo[ids], table.hi[ids]))
    np.testing.assert_array_equal(pos[:, 0], np.clip(table.start[ids] + offsets, table.lo[ids], table.hi[ids]))
    # Shifted windows never leave their episode.
    ends = np.cumsum(LENGTHS)
    ep = np.searchsorted(ends, batch["actions"][..., 0], side="right")
    np.testing.assert_array_equal(ep, np.broadcast_to(table.episode[ids][:, None], ep.shape))


def test_action_start_at_last_obs_step(store, dataset):
    key = jax.random.key(5)
    batch = _sample_jit(dataset, key, batch_size=16, max_offset=0, action_start=1)
    ids, offsets = _indices_jit(dataset, key, batch_size=16)
    want = _host_batch(store, np.asarray(ids), np.asarray(offsets), action_start=1)
    np.testing.assert_array_equal(np.asarray(batch["actions"]), want["actions"])
    np.testing.assert_array_equal(np.asarray(batch["actions"])[:, 0, 0], np.asarray(batch["obs"])[:, 1, 0].round())


def test_epoch_ids_and_sampling_inside_scan(dataset):
    w = dataset.num_windows
    ids = np.asarray(jax.jit(epoch_window_ids, static_argnums=(1, 2))(jax.random.key(0), w, 7))
    assert ids.shape == (-(-w // 7), 7)
    assert set(ids.ravel().tolist()) == set(range(w))
    counts = np.bincount(ids.ravel(), minlength=w)
    assert counts.min() == 1 and counts.sum() - w == ids.size - w

    @jax.jit
    def epoch(ds, key):
        # The trainer's pattern: the dataset is a jit argument and batches are gathered in a scan.
        def step(carry, xs):
            i, batch_ids = xs
            b = gather_batch(ds, batch_ids, jax.random.fold_in(key, i), max_offset=2)
            return carry + b["actions"].sum(), None
        order = epoch_window_ids(key, ds.num_windows, 7)
        return jax.lax.scan(step, jnp.zeros(()), (jnp.arange(order.shape[0]), order))[0]

    assert np.isfinite(float(epoch(dataset, jax.random.key(2))))


def test_to_device_and_sampler_errors(store, dataset):
    short = store.select_episodes([2])  # 3 frames only
    with pytest.raises(ValueError, match="no training windows"):
        to_device(short)
    with pytest.raises(ValueError, match="stay_keys names unknown"):
        to_device(store, stay_keys=("nope",))
    with pytest.raises(ValueError, match="n_obs_steps - 1 \\+ n_action_steps"):
        to_device(store, horizon=8, n_obs_steps=2, n_action_steps=8)
    with pytest.raises(ValueError, match="horizon = 8 but"):
        sample_batch(dataset, jax.random.key(0), 4, horizon=8)
    with pytest.raises(ValueError, match="max_offset"):
        sample_batch(dataset, jax.random.key(0), 4, max_offset=-1)
    default = to_device(store)
    assert default.obs_shift == (True, True) and default.image_shift == (False,)


def test_normalize_dataset_applies_training_fit(store, dataset):
    normalizer = pytest.importorskip("secd_jax.normalizer")
    train = store.select_episodes([0, 1, 3])
    obs_params = normalizer.fit(train.state_obs(), "limits")
    act_params = normalizer.fit(train.actions.astype(np.float32), "limits")
    normed = normalize_dataset(dataset, obs_params, act_params)
    np.testing.assert_allclose(np.asarray(normed.obs), np.asarray(normalizer.normalize(obs_params, dataset.obs)))
    np.testing.assert_allclose(np.asarray(normed.actions),
                               np.asarray(normalizer.normalize(act_params, dataset.actions)))
    assert normed.window_start is dataset.window_start
    train_rows = np.asarray(normed.obs)[: LENGTHS[0] + LENGTHS[1]]
    assert train_rows.min() >= -1 - 1e-6 and train_rows.max() <= 1 + 1e-6


# ------------------------------------------------------------------------------ neighbour index
def _random_store(seed=1, lengths=(20, 25, 18, 30, 22)):
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    return EpisodeStore(obs={"pos": rng.normal(size=(n, 3)), "vel": rng.normal(size=(n, 2))},
                        actions=rng.normal(size=(n, 2)), episode_ends=np.cumsum(lengths), obs_keys=("pos", "vel"))


@pytest.mark.parametrize("block", [7, 512])
def test_neighbor_index_is_the_exact_k_nearest_windows_of_other_episodes(block):
    from secd_jax.data.sampler import build_neighbor_index, window_features

    st = _random_store()
    ds = to_device(st, horizon=16, n_obs_steps=2, n_action_steps=8)
    assert ds.num_neighbors == 0 and "neighbor_actions" not in gather_batch(ds, jnp.arange(3), jax.random.PRNGKey(0))
    got = build_neighbor_index(ds, 5, block=block)
    f = np.asarray(window_features(ds), np.float64)
    table = build_window_table(st.episode_ends, 16, 2, 8)
    d = np.linalg.norm(f[:, None] - f[None], axis=-1)
    d[table.lo[:, None] == table.lo[None, :]] = np.inf  # own episode excluded
    want = np.argsort(d, axis=1, kind="stable")[:, :5]
    np.testing.assert_array_equal(np.asarray(got.neighbor_window), want)
    np.testing.assert_allclose(np.asarray(got.neighbor_distance), np.take_along_axis(d, want, 1), rtol=1e-5, atol=1e-6)
    assert got.num_neighbors == 5 and np.all(table.lo[want] != table.lo[:, None])
    # window_features: each window's state-vector history at offset 0, from the host window table
    hist = np.clip(table.start[:, None] + np.arange(2), table.lo[:, None], table.hi[:, None])
    np.testing.assert_allclose(f, st.state_obs()[hist].reshape(len(hist), -1), rtol=1e-6)


def test_neighbor_index_picks_the_nearest_despite_far_offsets_and_close_pairs():
    """Features far from 0 with neighbours 1e-3 apart: the matmul expansion alone cancels badly; the
    centred features and the exact re-rank still find the exact nearest."""
    from secd_jax.data.sampler import build_neighbor_index, window_features

    st = _random_store(seed=3)
    obs = {k: 1e3 + 1e-3 * v for k, v in st.obs.items()}
    st = EpisodeStore(obs=obs, actions=st.actions, episode_ends=st.episode_ends, obs_keys=st.obs_keys)
    ds = to_device(st, horizon=16, n_obs_steps=2, n_action_steps=8)
    got = build_neighbor_index(ds, 2)
    f = np.asarray(window_features(ds), np.float64)
    table = build_window_table(st.episode_ends, 16, 2, 8)
    d = np.linalg.norm(f[:, None] - f[None], axis=-1)
    d[table.lo[:, None] == table.lo[None, :]] = np.inf
    np.testing.assert_array_equal(np.asarray(got.neighbor_window), np.argsort(d, axis=1, kind="stable")[:, :2])


def test_normalising_an_indexed_dataset_is_refused():
    from secd_jax import normalizer
    from secd_jax.data.sampler import build_neighbor_index

    st = _random_store()
    ds = build_neighbor_index(to_device(st, horizon=16, n_obs_steps=2, n_action_steps=8), 2)
    with pytest.raises(ValueError, match="normalise first"):
        normalize_dataset(ds, normalizer.fit(st.state_obs()))


@pytest.mark.parametrize("offsets", [None, [0, 3, 1, 9]])
def test_batches_of_an_indexed_dataset_carry_their_neighbours_chunks(offsets):
    from secd_jax.data.sampler import build_neighbor_index, gather_windows

    st = _random_store()
    ds = build_neighbor_index(to_device(st, horizon=16, n_obs_steps=2, n_action_steps=8), 3)
    ids = jnp.array([0, 5, 17, 40], jnp.int32)
    off = None if offsets is None else jnp.asarray(offsets, jnp.int32)
    batch = gather_windows(ds, ids, off, action_start=1)
    assert batch["neighbor_actions"].shape == (4, 3, 16, 2) and batch["neighbor_distance"].shape == (4, 3)
    nbr = np.asarray(ds.neighbor_window)[np.asarray(ids)]
    room = np.asarray(ds.window_room)[nbr]
    n_off = np.zeros_like(nbr) if offsets is None else np.minimum(np.asarray(offsets)[:, None], room)
    for j in range(3):  # neighbour j of each anchor is read exactly as a batch of those windows would be
        ref = gather_windows(ds, jnp.asarray(nbr[:, j]), jnp.asarray(n_off[:, j]), action_start=1)["actions"]
        np.testing.assert_array_equal(np.asarray(batch["neighbor_actions"][:, j]), np.asarray(ref))
    np.testing.assert_array_equal(batch["neighbor_distance"], np.asarray(ds.neighbor_distance)[np.asarray(ids)])
    # jittable and through sample_batch as the trainer draws
    b = _sample_jit(ds, jax.random.PRNGKey(0), batch_size=6)
    assert b["neighbor_actions"].shape == (6, 3, 16, 2)


def test_neighbor_index_bad_input():
    from secd_jax.data.sampler import build_neighbor_index

    ds = to_device(_random_store(lengths=(20, 25)), horizon=16, n_obs_steps=2, n_action_steps=8)
    with pytest.raises(ValueError, match="num_neighbors"):
        build_neighbor_index(ds, 0)
    with pytest.raises(ValueError, match="windows of other episodes"):
        build_neighbor_index(ds, 1000)
