"""EpisodeStore, the RoboMimic HDF5 and DP zarr importers, load_dataset (files built in tmp_path)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from secd_jax.data.episodes import (EXECUTED_ACTIONS, DatasetConfig, EpisodeStore, IncompleteDemoFileError,
                                    from_robomimic_hdf5, from_zarr, load_dataset, read_robomimic_hdf5, stepped_actions)
from secd_jax.data.split import split_store

KEYS = {"object": 5, "robot0_eef_pos": 3, "robot0_gripper_qpos": 2}


def _demo_arrays(rng, length, keys=KEYS, da=4):
    obs = {k: rng.normal(size=(length, d)) for k, d in keys.items()}
    return obs, rng.normal(size=(length, da))


def write_robomimic(path, lengths, *, seed=0, order=None, data_attrs=None, root_attrs=None, keys=KEYS):
    """A RoboMimic-layout file: data/demo_i/{obs/<key>, actions, states, rewards, dones} + attributes.

    Demos are written in `order` (a permutation of their indices) to check the reader sorts them.
    Returns {demo index: (obs dict, actions)}.
    """
    rng = np.random.default_rng(seed)
    content = {i: _demo_arrays(rng, n, keys) for i, n in enumerate(lengths)}
    with h5py.File(path, "w") as f:
        f.attrs.update(root_attrs or {})
        data = f.create_group("data")
        for i in (order if order is not None else range(len(lengths))):
            obs, actions = content[i]
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = len(actions)
            for k, v in obs.items():
                g.create_dataset(f"obs/{k}", data=v)
                g.create_dataset(f"next_obs/{k}", data=v)
            g.create_dataset("actions", data=actions)
            g.create_dataset("states", data=rng.normal(size=(len(actions), 7)))
            g.create_dataset("rewards", data=np.zeros(len(actions)))
            g.create_dataset("dones", data=np.zeros(len(actions), dtype=np.int64))
        data.attrs["total"] = int(sum(lengths))
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}})
        data.attrs.update(data_attrs or {})
        mask = f.create_group("mask")
        mask.create_dataset("train", data=np.array([f"demo_{i}".encode() for i in range(len(lengths))]))
    return content


def test_robomimic_round_trip_and_demo_ordering(tmp_path):
    lengths = [5, 9, 3, 7, 4, 6, 8, 2, 5, 6, 11, 4]  # demo_10 and demo_11 must come after demo_9
    order = np.random.default_rng(1).permutation(len(lengths))
    path = tmp_path / "low_dim.hdf5"
    content = write_robomimic(path, lengths, order=order)
    keys = ("robot0_eef_pos", "object")  # config order, not file order, defines the state vector
    store = from_robomimic_hdf5(path, keys)
    assert store.episode_names == tuple(f"demo_{i}" for i in range(12))
    np.testing.assert_array_equal(store.episode_ends, np.cumsum(lengths))
    assert store.low_dim_keys == keys and store.obs_dims == (3, 5) and store.image_keys == ()
    state = store.state_obs()
    assert state.shape == (sum(lengths), 8) and state.dtype == np.float32
    for i in range(12):
        ep = store.episode(i)
        obs, actions = content[i]
        np.testing.assert_array_equal(ep["actions"], actions)
        np.testing.assert_array_equal(ep["obs"]["object"], obs["object"])
        lo, hi = store.episode_starts[i], store.episode_ends[i]
        np.testing.assert_allclose(state[lo:hi], np.concatenate([obs["robot0_eef_pos"], obs["object"]], 1), rtol=1e-6)
    assert store.metadata["env_args"]["env_name"] == "Lift" and store.metadata["total"] == sum(lengths)
    assert store.metadata["filter_keys"] == ["train"]
    # max_episodes keeps the first demos by integer index.
    first3 = from_robomimic_hdf5(path, keys, max_episodes=3)
    assert first3.episode_names == ("demo_0", "demo_1", "demo_2") and first3.num_frames == 17


def test_robomimic_image_keys_and_scalar_obs(tmp_path):
    path = tmp_path / "image.hdf5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for i, n in enumerate([4, 6]):
            g = f.create_group(f"data/demo_{i}")
            g.attrs["num_samples"] = n
            g.create_dataset("obs/agentview_image", data=rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8))
            g.create_dataset("obs/gripper", data=rng.normal(size=(n,)))
            g.create_dataset("actions", data=rng.normal(size=(n, 2)))
    store = load_dataset(path, ["agentview_image", "gripper"])
    assert store.image_keys == ("agentview_image",) and store.low_dim_keys == ("gripper",)
    assert store.obs["agentview_image"].dtype == np.uint8 and store.obs["gripper"].shape == (10, 1)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda f: f["data/demo_1/obs"].move("object", "obj"),
         r"no key 'object'; available obs keys: \['obj'"),
        (lambda f: f["data/demo_0"].move("actions", "acts"), r"no action dataset 'actions'; available: \['acts'"),
        (lambda f: (f["data/demo_2/obs"].__delitem__("object"),
                    f["data/demo_2/obs"].create_dataset("object", data=np.zeros((3, 5)))),
         r"demo_2/obs/object has shape \[3, 5\] but actions has 7 steps"),
        (lambda f: f["data/demo_1/obs/robot0_eef_pos"].__setitem__((2, 1), np.nan),
         r"obs\['robot0_eef_pos'\] holds NaN/inf in demo_1 \(episode index 1\) at step 2"),
        (lambda f: f["data/demo_2/actions"].__setitem__((6, 0), np.inf), r"actions holds NaN/inf in demo_2"),
        (lambda f: f["data"].attrs.__setitem__("secd_complete", False), "incomplete"),
        (lambda f: f.attrs.__setitem__("complete", False), "incomplete"),
        (lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 99), "num_samples = 99"),
        (lambda f: f["data"].attrs.__setitem__("total", 3), "total = 3"),
    ],
    ids=["missing_obs_key", "missing_action_key", "shape_mismatch", "nan_obs", "inf_action", "incomplete_data_attr",
         "incomplete_root_attr", "num_samples", "total"],
)
def test_robomimic_bad_inputs(tmp_path, mutate, match):
    path = tmp_path / "bad.hdf5"
    write_robomimic(path, [4, 5, 7])
    with h5py.File(path, "r+") as f:
        mutate(f)
    with pytest.raises(ValueError, match=match):
        from_robomimic_hdf5(path, ["object", "robot0_eef_pos"])


def test_robomimic_empty_and_foreign_files(tmp_path):
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("data")
    with pytest.raises(ValueError, match="holds no demos"):
        from_robomimic_hdf5(empty, ["object"])
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("x", data=[1.0])
    with pytest.raises(ValueError, match=r"no 'data' group.*\['x'\]"):
        load_dataset(foreign, ["object"])
    complete = tmp_path / "complete.hdf5"
    write_robomimic(complete, [3], data_attrs={"secd_complete": True})
    assert from_robomimic_hdf5(complete, ["object"]).num_episodes == 1
    with pytest.raises(FileNotFoundError):
        from_robomimic_hdf5(tmp_path / "missing.hdf5", ["object"])


def test_read_robomimic_hdf5_demo_by_demo(tmp_path):
    """The one reader: every obs key by default, the extras per demo, env_args parsed, names in index
    order; `states` is optional, `rewards`/`dones` are not; from_robomimic_hdf5 reads the same arrays."""
    path = tmp_path / "d.hdf5"
    content = write_robomimic(path, [4, 6, 3], order=[2, 0, 1])
    f = read_robomimic_hdf5(path)
    assert f["names"] == ["demo_0", "demo_1", "demo_2"] and len(f["demos"]) == 3
    assert f["env_args"]["env_name"] == "Lift" and f["metadata"]["env_args"] == f["env_args"]
    assert f["metadata"]["total"] == 13 and f["metadata"]["filter_keys"] == ["train"]
    store = from_robomimic_hdf5(path, ["object"])
    for i, ep in enumerate(f["demos"]):
        obs, actions = content[i]
        assert set(ep["obs"]) == set(KEYS)
        np.testing.assert_array_equal(ep["actions"], actions)
        np.testing.assert_array_equal(ep["obs"]["object"], obs["object"])
        np.testing.assert_array_equal(store.episode(i)["obs"]["object"], ep["obs"]["object"])
        assert ep["states"].shape == (len(actions), 7) and ep["rewards"].shape == ep["dones"].shape == (len(actions),)
    sub = read_robomimic_hdf5(path, ["object"], max_episodes=2, extras=())
    assert list(sub["demos"][0]) == ["obs", "actions"] and list(sub["demos"][0]["obs"]) == ["object"]
    assert sub["names"] == ["demo_0", "demo_1"]
    with h5py.File(path, "r+") as h:
        del h["data/demo_1/states"]
    assert read_robomimic_hdf5(path)["demos"][1]["states"] is None
    with h5py.File(path, "r+") as h:
        del h["data/demo_2/rewards"]
    with pytest.raises(IncompleteDemoFileError, match=r"demo_2 has no 'rewards' dataset"):
        read_robomimic_hdf5(path)
    assert from_robomimic_hdf5(path, ["object"]).num_episodes == 3  # training needs no rewards


def test_stepped_actions_are_the_executed_ones_of_a_perturbed_file(tmp_path):
    """A DART file's executed_actions are read as an optional extra (checked for length like any other)
    and are what its simulator was stepped with; training's reader keeps the labels."""
    path = tmp_path / "d.hdf5"
    content = write_robomimic(path, [4, 3])
    executed = np.full((4, 4), 0.5)
    with h5py.File(path, "r+") as h:
        h.create_dataset(f"data/demo_0/{EXECUTED_ACTIONS}", data=executed)
    extras = ("states", "rewards", "dones", EXECUTED_ACTIONS)
    f = read_robomimic_hdf5(path, extras=extras, optional=("states", EXECUTED_ACTIONS))
    d0, d1 = f["demos"]
    np.testing.assert_array_equal(stepped_actions(d0), executed)
    np.testing.assert_array_equal(d0["actions"], content[0][1])  # the label
    assert d1[EXECUTED_ACTIONS] is None
    np.testing.assert_array_equal(stepped_actions(d1), content[1][1])
    np.testing.assert_array_equal(from_robomimic_hdf5(path, ["object"]).actions[:4], content[0][1])
    with h5py.File(path, "r+") as h:
        del h[f"data/demo_0/{EXECUTED_ACTIONS}"]
        h.create_dataset(f"data/demo_0/{EXECUTED_ACTIONS}", data=executed[:2])
    with pytest.raises(IncompleteDemoFileError, match=EXECUTED_ACTIONS):
        read_robomimic_hdf5(path, extras=extras, optional=("states", EXECUTED_ACTIONS))


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda f: f["data"].attrs.__setitem__("complete", False), "did not finish"),
        (lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 1), "num_samples = 1"),
        (lambda f: f["data"].attrs.__setitem__("total", 3), "total = 3"),
        (lambda f: (f["data/demo_1"].__delitem__("dones"), f["data/demo_1"].create_dataset("dones", data=np.zeros(2))),
         r"demo_1/dones has shape \[2\] but actions has 5 steps"),
    ],
    ids=["unfinished", "num_samples", "total", "short_extra"],
)
def test_incomplete_files_raise_incomplete_demo_file_error(tmp_path, mutate, match):
    path = tmp_path / "bad.hdf5"
    write_robomimic(path, [4, 5, 7])
    with h5py.File(path, "r+") as f:
        mutate(f)
    with pytest.raises(IncompleteDemoFileError, match=match):
        read_robomimic_hdf5(path)


def test_truncated_file_raises_incomplete_demo_file_error(tmp_path):
    path = tmp_path / "d.hdf5"
    write_robomimic(path, [40, 50, 70])
    data = path.read_bytes()
    for cut in (len(data) // 2, 0):
        short = tmp_path / f"cut{cut}.hdf5"
        short.write_bytes(data[:cut])
        with pytest.raises(IncompleteDemoFileError, match="truncated"):
            read_robomimic_hdf5(short)
        with pytest.raises(IncompleteDemoFileError, match="truncated"):
            from_robomimic_hdf5(short, ["object"])


def test_episode_store_validation_and_selection():
    rng = np.random.default_rng(0)
    obs = {"a": rng.normal(size=(10, 2))}
    with pytest.raises(ValueError, match=r"episode_ends\[-1\] must equal"):
        EpisodeStore(obs=obs, actions=np.zeros((10, 1)), episode_ends=np.array([4, 9]))
    with pytest.raises(ValueError, match="strictly increasing"):
        EpisodeStore(obs=obs, actions=np.zeros((10, 1)), episode_ends=np.array([4, 4, 10]))
    with pytest.raises(ValueError, match=r"obs\['a'\] must have N = 11"):
        EpisodeStore(obs=obs, actions=np.zeros((11, 1)), episode_ends=np.array([11]))
    with pytest.raises(ValueError, match="no episodes"):
        EpisodeStore(obs={"a": np.zeros((0, 2))}, actions=np.zeros((0, 1)), episode_ends=np.zeros(0, np.int64))
    store = EpisodeStore(obs=obs, actions=rng.normal(size=(10, 1)), episode_ends=np.array([3, 7, 10]))
    sub = store.select_episodes([2, 0])
    np.testing.assert_array_equal(sub.episode_ends, [3, 6])
    np.testing.assert_array_equal(sub.obs["a"], np.concatenate([obs["a"][7:10], obs["a"][0:3]]))
    assert sub.episode_names == ("episode 2", "episode 0")
    with pytest.raises(ValueError):
        store.actions[0, 0] = 1.0  # read-only arrays


def test_split_store_disjoint_episodes(tmp_path):
    path = tmp_path / "d.hdf5"
    write_robomimic(path, list(range(3, 63)))  # 60 demos -> round(1.2) = 1 val episode
    store = from_robomimic_hdf5(path, ["object"])
    train, val = split_store(store)
    assert val.num_episodes == 1 and train.num_episodes == 59
    assert not set(train.episode_names) & set(val.episode_names)
    assert train.num_frames + val.num_frames == store.num_frames
    train2, val2 = split_store(store)
    assert train2.episode_names == train.episode_names and val2.episode_names == val.episode_names


# ---- zarr ------------------------------------------------------------------------------------------

def write_dp_zarr(path, lengths, *, seed=0, zip_store=False, episode_ends=None):
    """A DP replay buffer (zarr v2): data/{action, state, img}, meta/episode_ends, Blosc-compressed."""
    zarr = pytest.importorskip("zarr")
    numcodecs = pytest.importorskip("numcodecs")
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    arrays = {"action": rng.normal(size=(n, 2)).astype(np.float32),
              "state": rng.normal(size=(n, 5)).astype(np.float32),
              "img": rng.integers(0, 255, (n, 6, 6, 3), dtype=np.uint8)}
    store = zarr.storage.ZipStore(str(path), mode="w") if zip_store else str(path)
    root = zarr.open_group(store, mode="w", zarr_format=2)
    blosc = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.NOSHUFFLE)
    for k, v in arrays.items():
        root.create_array(f"data/{k}", shape=v.shape, dtype=v.dtype, chunks=(4,) + v.shape[1:], compressors=blosc)[:] = v
    ends = np.cumsum(lengths) if episode_ends is None else np.asarray(episode_ends)
    root.create_array("meta/episode_ends", shape=ends.shape, dtype=np.int64, compressors=None)[:] = ends
    if zip_store:
        store.close()
    return arrays


@pytest.mark.parametrize("zip_store", [False, True], ids=["directory", "zip"])
def test_zarr_round_trip(tmp_path, zip_store):
    path = tmp_path / ("replay.zarr.zip" if zip_store else "replay.zarr")
    arrays = write_dp_zarr(path, [5, 9, 3], zip_store=zip_store)
    assert zip_store or '"zarr_format": 2' in (path / "data" / "action" / ".zarray").read_text()
    store = load_dataset(DatasetConfig(str(path), ("state", "img")))
    np.testing.assert_array_equal(store.episode_ends, [5, 14, 17])
    np.testing.assert_array_equal(store.actions, arrays["action"])
    np.testing.assert_array_equal(store.obs["img"], arrays["img"])
    np.testing.assert_array_equal(store.state_obs(), arrays["state"])
    assert store.image_keys == ("img",) and store.metadata["format"] == "dp_zarr"
    assert load_dataset(path, ["state"], max_episodes=2).episode_ends.tolist() == [5, 14]


def test_zarr_bad_inputs(tmp_path):
    write_dp_zarr(tmp_path / "a.zarr", [4, 4])
    with pytest.raises(ValueError, match=r"no key 'keypoint'; available keys: \['action', 'img', 'state'\]"):
        from_zarr(tmp_path / "a.zarr", ["keypoint"])
    write_dp_zarr(tmp_path / "b.zarr", [4, 4], episode_ends=[4, 6])
    with pytest.raises(ValueError, match=r"data/state has shape \[8, 5\] but meta/episode_ends\[-1\] = 6"):
        from_zarr(tmp_path / "b.zarr", ["state"])
    write_dp_zarr(tmp_path / "c.zarr", [4], episode_ends=np.zeros(0, np.int64))
    with pytest.raises(ValueError, match="holds no episodes"):
        from_zarr(tmp_path / "c.zarr", ["state"])
    with pytest.raises(ValueError, match="cannot tell the dataset format"):
        load_dataset(tmp_path / "x.npz", ["state"])
    with pytest.raises(ValueError, match="obs_keys"):
        DatasetConfig("x.zarr", ())
