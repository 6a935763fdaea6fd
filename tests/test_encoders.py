"""Observation encoders: DP's low-dim convention, state MLP, tiny GroupNorm ResNet on 84x84, validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax.nn import encoders as E
from secd_jax.nn import layers as L

_apply = jax.jit(E.apply, static_argnums=1)

# Tiny image encoder: 2 stages of 8/16 channels, one block each, 4 keypoints.
TINY_IMG = dict(image_widths=(8, 16), image_blocks=1, group_size=4, num_keypoints=4, image_feature_dim=6)
RNG = np.random.default_rng(0)


def _state(b=2, t=2, d=7):
    return RNG.standard_normal((b, t, d)).astype(np.float32)


def _image(b=2, t=2, h=84, w=84):
    return RNG.integers(0, 256, (b, t, h, w, 3), dtype=np.uint8)


def test_state_encoder_is_dp_flatten():
    cfg = E.state_encoder_config(7)
    obs = _state()
    assert E.init(jax.random.key(0), cfg) == {}
    feats = E.apply({}, cfg, obs)
    assert E.feature_dim(cfg) == 14 and feats.shape == (2, 14)
    np.testing.assert_array_equal(np.asarray(feats), obs.reshape(2, 14))  # step 0 first, then step 1


def test_state_mlp_is_applied_per_step():
    cfg = E.state_encoder_config(7, mlp_dims=(32, 5))
    params = E.init(jax.random.key(1), cfg)
    assert [params["mlp"][f"layer{i}"]["w"].shape for i in range(2)] == [(7, 32), (32, 5)]
    obs = _state()
    feats = np.asarray(_apply(params, cfg, obs))
    assert feats.shape == (2, E.feature_dim(cfg)) == (2, 10)
    ref = L.linear(params["mlp"]["layer1"], L.mish(L.linear(params["mlp"]["layer0"], jnp.asarray(obs))))
    np.testing.assert_allclose(feats, np.asarray(ref).reshape(2, 10), rtol=1e-6, atol=1e-6)
    obs2 = obs.copy()
    obs2[:, 1] += 1.0  # changing step 1 leaves step 0's features alone
    feats2 = np.asarray(_apply(params, cfg, obs2))
    np.testing.assert_array_equal(feats2[:, :5], feats[:, :5])
    assert np.abs(feats2[:, 5:] - feats[:, 5:]).max() > 1e-3


@pytest.fixture(scope="module")
def image_setup():
    cfg = E.EncoderConfig(low_dim=(("eef", 3), ("gripper", 2)), image_keys=("agentview",), **TINY_IMG)
    return cfg, E.init(jax.random.key(2), cfg)


def test_image_and_low_dim_dict_84x84(image_setup):
    cfg, params = image_setup
    img = _image()
    obs = {"agentview": img, "eef": _state(d=3), "gripper": _state(d=2)}
    feats = _apply(params, cfg, obs)
    assert E.step_feature_dim(cfg) == 6 + 5 and feats.shape == (2, E.feature_dim(cfg)) == (2, 22)
    f = np.asarray(feats).reshape(2, 2, 11)
    # Per step: [image features, eef, gripper], as DP's MultiImageObsEncoder orders them.
    np.testing.assert_array_equal(f[..., 6:9], obs["eef"])
    np.testing.assert_array_equal(f[..., 9:], obs["gripper"])
    assert np.all(np.isfinite(f)) and np.abs(f[..., :6]).max() > 0
    # uint8 images == float images / 255.
    obs_f = {**obs, "agentview": img.astype(np.float32) / 255.0}
    np.testing.assert_allclose(np.asarray(_apply(params, cfg, obs_f)), np.asarray(feats), rtol=1e-5, atol=1e-5)


def test_resnet18_size_and_224_shapes():
    full = E.EncoderConfig(image_keys=("cam",))
    shapes = L.spec_shapes(E.param_specs(full))
    # torchvision resnet18 without fc (11,176,512; GroupNorm has BatchNorm's affine count)
    # + keypoint 1x1 conv 512 -> 32 + Linear(64, 64).
    assert L.count_params(shapes) == 11_176_512 + (512 * 32 + 32) + (64 * 64 + 64)
    assert E.feature_dim(full) == 2 * 64
    for pool in E.POOLS:
        cfg = E.EncoderConfig(image_keys=("cam",), pool=pool, **{**TINY_IMG, "image_widths": (8, 8, 16, 16)})
        out = jax.eval_shape(lambda p, o: E.apply(p, cfg, o), L.spec_shapes(E.param_specs(cfg)),
                             jax.ShapeDtypeStruct((3, 2, 224, 224, 3), jnp.uint8))
        assert out.shape == (3, 12) and out.dtype == jnp.float32


def test_spatial_softmax_finds_a_peak():
    h, w = 5, 7
    x = np.full((1, h, w, 2), -50.0, np.float32)
    x[0, 0, 0, 0] = 50.0          # top-left -> (-1, -1)
    x[0, 4, 3, 1] = 50.0          # bottom row, middle column -> (0, 1)
    kp = np.asarray(E._spatial_softmax(jnp.asarray(x)))
    np.testing.assert_allclose(kp, [[-1.0, -1.0, 0.0, 1.0]], atol=1e-5)


def test_avg_pool_encoder_runs_on_bare_array():
    cfg = E.EncoderConfig(image_keys=("cam",), pool="avg", **TINY_IMG)
    params = E.init(jax.random.key(3), cfg)
    assert params["images"]["cam"]["proj"]["w"].shape == (16, 6)
    feats = _apply(params, cfg, _image(b=2, t=2, h=40, w=48))
    assert feats.shape == (2, 12) and bool(jnp.all(jnp.isfinite(feats)))


# ----------------------------------------------------------------------------------------- validation
def test_bad_obs_raise(image_setup):
    cfg, params = image_setup
    good = {"agentview": _image(h=32, w=32), "eef": _state(d=3), "gripper": _state(d=2)}
    nan = _state(d=3)
    nan[1, 0, 2] = np.nan
    cases = [
        ({"eef": _state(d=4)}, r"obs\['eef'\] must have shape \[\?, 2, 3\]"),
        ({"eef": _state(t=3, d=3)}, r"obs\['eef'\] must have shape"),
        ({"eef": nan}, r"obs\['eef'\] must be finite"),
        ({"eef": _state(d=3).astype(np.int32)}, r"obs\['eef'\] must be a float array"),
        ({"gripper": _state(b=3, d=2)}, "batch 3"),
        ({"agentview": _image(h=32, w=32)[..., :1]}, r"\[B, n_obs_steps, H, W, 3\]"),
        ({"agentview": _image(h=32, w=32).astype(np.int32)}, "uint8 or float"),
        ({"agentview": _image(h=32, w=32).astype(np.float32)}, r"must lie in \[0, 1\]"),
        ({"agentview": _image(h=16, w=16)}, "at least 32x32"),
    ]
    for override, msg in cases:
        with pytest.raises(ValueError, match=msg):
            E.apply(params, cfg, {**good, **override})
    with pytest.raises(ValueError, match=r"missing key\(s\) \['gripper'\]"):
        E.apply(params, cfg, {k: v for k, v in good.items() if k != "gripper"})
    with pytest.raises(ValueError, match="bare array"):
        E.apply(params, cfg, good["eef"])
    assert E.check_obs(cfg, good) == 2
    with pytest.raises(ValueError, match="compute_dtype"):
        E.apply(params, cfg, good, compute_dtype="float16")


@pytest.mark.parametrize("kwargs,field", [
    (dict(), "at least one input"),
    (dict(low_dim=(("s", 0),)), "low_dim"),
    (dict(low_dim=(("s", 3), ("s", 2))), "unique"),
    (dict(low_dim=(("s", 3),), n_obs_steps=0), "n_obs_steps"),
    (dict(image_keys=("c",), mlp_dims=(4,)), "mlp_dims needs low_dim"),
    (dict(image_keys=("c",), image_widths=(8, 12), group_size=8), r"image_widths\[1\]"),
    (dict(image_keys=("c",), pool="max"), "pool"),
    (dict(image_keys="cam"), "image_keys"),
])
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        E.EncoderConfig(**kwargs)
