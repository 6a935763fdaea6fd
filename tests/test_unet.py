"""DP's ConditionalUnet1D: golden parity (float64), PyTorch reference parity, exact parameter counts,
knobs (conv_impl, fuse_film, bf16 compute, second index embedding) and bad inputs. Reference weights are
loaded with secd_jax.nn.torch_convert (state_dict I/O is tested in tests/test_torch_convert.py)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from secd_jax.nn import layers as L
from secd_jax.nn import torch_convert, unet

ROOT = pathlib.Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("torch_unet", ROOT / "benchmarks" / "torch_unet.py")
torch_unet = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(torch_unet)

# One compiled program per (cfg, dtype, impl), shared by every test.
_apply = jax.jit(unet.apply, static_argnums=1, static_argnames=("compute_dtype", "conv_impl"))
_features = jax.jit(unet.apply_features, static_argnums=1,
                    static_argnames=("return_down", "compute_dtype", "conv_impl"))

TINY = unet.UNetConfig(input_dim=3, global_cond_dim=5, diffusion_step_embed_dim=16, down_dims=(8, 16, 16),
                       kernel_size=3, n_groups=4)
B, T = 2, 8


@pytest.fixture(scope="module")
def tiny_params():
    return jax.jit(unet.init, static_argnums=1)(jax.random.key(0), TINY)


def _inputs(cfg: unet.UNetConfig, b: int = B, t: int = T, seed: int = 1, dtype=np.float32):
    rng = np.random.default_rng(seed)
    sample = rng.standard_normal((b, t, cfg.input_dim)).astype(dtype)
    timestep = np.arange(b) * 37 % 100
    cond = rng.standard_normal((b, cfg.global_cond_dim)).astype(dtype) if cfg.global_cond_dim else None
    return sample, timestep, cond


def _golden(data_dir):
    d = np.load(data_dir / "golden" / "dp_unet_small.npz")
    meta = json.loads((data_dir / "golden" / "dp_unet_small.json").read_text())
    return d, meta


# ------------------------------------------------------------------------------------------- parity
def test_golden_parity_float64(x64, data_dir):
    """conv_impl 'xla'; 'im2col' is checked in float64 against the PyTorch reference (which matches the
    golden output exactly) in test_random_torch_model_loads_and_matches."""
    d, meta = _golden(data_dir)
    cfg = unet.UNetConfig(**meta["config"])
    assert unet.param_count(cfg) == meta["n_params"] == 1_037_444
    params = torch_convert.from_torch_state_dict({k[6:]: d[k] for k in d.files if k.startswith("param/")}, cfg)
    assert params["final"]["out"]["w"].dtype == jnp.float64
    y = _apply(params, cfg, jnp.asarray(d["input/sample"]), jnp.asarray(d["input/timestep"]),
               jnp.asarray(d["input/global_cond"]))
    assert y.dtype == jnp.float64 and y.shape == d["output"].shape
    np.testing.assert_allclose(np.asarray(y), d["output"], rtol=0, atol=1e-9)


def test_torch_reference_matches_golden(data_dir):
    d, meta = _golden(data_dir)
    model = torch_unet.from_config(meta["config"]).double()
    model.load_state_dict(torch_unet.load_npz_state_dict(str(data_dir / "golden" / "dp_unet_small.npz")))
    assert sum(p.numel() for p in model.parameters()) == meta["n_params"]
    with torch.no_grad():
        y = model(torch.from_numpy(d["input/sample"]), torch.from_numpy(d["input/timestep"]),
                  torch.from_numpy(d["input/global_cond"]))
    np.testing.assert_allclose(y.numpy(), d["output"], rtol=0, atol=1e-12)


# Two extra corners of DP's knobs: shift-only FiLM / kernel 3 / 4 groups / 3 levels, and a single level
# (no up path) without a global condition and with float timesteps (flow matching feeds 100 t).
_TORCH_CASES = [
    dict(input_dim=3, global_cond_dim=5, diffusion_step_embed_dim=16, down_dims=(8, 16, 16), kernel_size=3,
         n_groups=4, cond_predict_scale=False),
    dict(input_dim=2, global_cond_dim=None, diffusion_step_embed_dim=8, down_dims=(16,), kernel_size=5,
         n_groups=2, cond_predict_scale=True),
]


@pytest.mark.parametrize("case", range(len(_TORCH_CASES)))
def test_random_torch_model_loads_and_matches(x64, case):
    kw = _TORCH_CASES[case]
    torch.manual_seed(case)
    model = torch_unet.ConditionalUnet1D(**kw).double()
    cfg = unet.UNetConfig(**kw)
    assert unet.param_count(cfg) == sum(p.numel() for p in model.parameters())
    sample, _, cond = _inputs(cfg, b=3, dtype=np.float64)
    timestep = np.array([0, 7, 99]) if case == 0 else np.array([0.0, 12.5, 100.0])
    with torch.no_grad():
        ref = model(torch.from_numpy(sample), torch.from_numpy(timestep),
                    None if cond is None else torch.from_numpy(cond)).numpy()
    params = torch_convert.from_torch_state_dict(model.state_dict(), cfg)
    impl = L.CONV_IMPLS[(case + 1) % 2]  # the golden test covers 'xla' on the other corner
    y = _apply(params, cfg, jnp.asarray(sample), jnp.asarray(timestep), None if cond is None else jnp.asarray(cond),
               conv_impl=impl)
    np.testing.assert_allclose(np.asarray(y), ref, rtol=0, atol=1e-10)


# ------------------------------------------------------------------------------------ parameter count
def test_full_size_parameter_count():
    cfg = unet.UNetConfig(input_dim=10, global_cond_dim=46, diffusion_step_embed_dim=256,
                          down_dims=(256, 512, 1024), kernel_size=5, n_groups=8, cond_predict_scale=True)
    assert unet.param_count(cfg) == 65_883_658
    for da, g, want in [(10, 40, 65_797_642), (20, 118, 66_933_780), (1, 0, None), (7, 3, None)]:
        n = unet.param_count(unet.UNetConfig(input_dim=da, global_cond_dim=g))
        assert n == 65_206_272 + 1_793 * da + 14_336 * g
        if want is not None:
            assert n == want


def test_second_index_embedding_adds_exactly_one_encoder():
    e = TINY.diffusion_step_embed_dim
    two = dataclasses.replace(TINY, second_index_embedding=True)
    assert unet.param_count(two) - unet.param_count(TINY) == (e * 4 * e + 4 * e) + (4 * e * e + e)
    plain = unet.param_shapes(TINY)
    assert "step_encoder2" not in plain


def test_init_follows_pytorch_defaults(tiny_params):
    p = tiny_params
    cond_dim = TINY.cond_dim
    res = p["down"]["level0"]["res0"]
    assert np.abs(np.asarray(res["film"]["w"])).max() <= 1 / math.sqrt(cond_dim)
    assert np.abs(np.asarray(res["conv0"]["conv"]["w"])).max() <= 1 / math.sqrt(TINY.input_dim * TINY.kernel_size)
    up = np.asarray(p["up"]["level0"]["upsample"]["w"])  # ConvTranspose fan_in = out * 4
    assert np.abs(up).max() <= 1 / math.sqrt(up.shape[2] * 4) and np.abs(up).max() > 0.9 / math.sqrt(up.shape[2] * 4)
    np.testing.assert_array_equal(np.asarray(res["conv0"]["norm"]["scale"]), 1.0)
    np.testing.assert_array_equal(np.asarray(res["conv0"]["norm"]["bias"]), 0.0)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(p))


# ----------------------------------------------------------------------------------- shapes and knobs
def test_features_down_maps_and_head(tiny_params):
    sample, ts, cond = _inputs(TINY)
    feats, downs = _features(tiny_params, TINY, sample, ts, cond, return_down=True)
    assert feats.shape == (B, T, TINY.down_dims[0])
    assert [d.shape for d in downs] == [(B, T, 8), (B, T // 2, 16), (B, T // 4, 16)]
    y = _apply(tiny_params, TINY, sample, ts, cond)
    np.testing.assert_allclose(np.asarray(unet.apply_head(tiny_params, TINY, feats)), np.asarray(y), atol=1e-6)
    # A scalar timestep broadcasts over the batch.
    enc = tiny_params["step_encoder"]
    e5 = unet._step_embedding(enc, 5, B, TINY.diffusion_step_embed_dim, jnp.float32, jnp.float32)
    np.testing.assert_allclose(np.asarray(e5), np.asarray(unet._step_embedding(
        enc, jnp.array([5, 5]), B, TINY.diffusion_step_embed_dim, jnp.float32, jnp.float32)))


def test_conv_impl_and_fused_film_agree(tiny_params):
    sample, ts, cond = _inputs(TINY)
    ref = np.asarray(_apply(tiny_params, TINY, sample, ts, cond))
    fused = dataclasses.replace(TINY, fuse_film=True, conv_impl="im2col")
    np.testing.assert_allclose(np.asarray(_apply(tiny_params, fused, sample, ts, cond)), ref, rtol=1e-5, atol=1e-5)


def _conv_groups(jaxpr) -> list[int]:
    """feature_group_count of every convolution in a jaxpr, sub-jaxprs (custom_vjp, pjit) included."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "conv_general_dilated":
            found.append(eqn.params["feature_group_count"])
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    found += _conv_groups(inner)
    return found


def test_vmapped_seeds_turn_xla_convolutions_into_grouped_ones_and_im2col_into_matmuls(tiny_params):
    """Why N vmapped seeds can cost more than N single seeds (issue #15 item 4, bench_sweep's seeds_N/xla
    against seeds_N/im2col): with per-seed weights, JAX batches lax.conv_general_dilated into ONE
    grouped convolution (feature_group_count = N) in the forward pass and in both gradients; im2col has
    no convolution, only matrix products with a batch dimension."""
    seeds = 3
    params = jax.tree.map(lambda x: jnp.stack([x] * seeds), tiny_params)
    sample, ts, cond = _inputs(TINY)

    def loss(p, impl):
        return jnp.sum(unet.apply(p, dataclasses.replace(TINY, conv_impl=impl), sample, ts, cond) ** 2)

    for impl in ("xla", "im2col"):
        jaxpr = jax.make_jaxpr(jax.vmap(jax.grad(lambda p: loss(p, impl))))(params).jaxpr
        groups = _conv_groups(jaxpr)
        if impl == "xla":
            # the first block's two convolutions read the shared (unbatched) input: their weights fold
            # into the output channels (dense, groups 1), forward and weight gradient; every
            # convolution of a per-seed activation is grouped
            assert set(groups) == {1, seeds} and groups.count(1) <= 4 < groups.count(seeds), groups
        else:
            assert groups == [], groups
    # one seed: dense convolutions
    assert set(_conv_groups(jax.make_jaxpr(jax.grad(lambda p: loss(p, "xla")))(tiny_params).jaxpr)) == {1}


def test_split_skip_equals_concatenation_float64(x64):
    """split_skip (two convs on x and the skip map instead of one on their concatenation) is the same
    function with the same parameters, for both conv implementations (float64, random parameters)."""
    params = jax.tree.map(lambda x: x.astype(jnp.float64), unet.init(jax.random.key(1), TINY))
    sample, ts, cond = (x.astype(jnp.float64) if x.dtype == jnp.float32 else x for x in _inputs(TINY))
    for impl in ("xla", "im2col"):
        cfg = dataclasses.replace(TINY, conv_impl=impl)
        split = dataclasses.replace(cfg, split_skip=True)
        np.testing.assert_allclose(np.asarray(unet.apply(params, split, sample, ts, cond)),
                                   np.asarray(unet.apply(params, cfg, sample, ts, cond)), rtol=1e-12, atol=1e-12)


def test_blocks_jit_equals_nojit(tiny_params):
    """Each building block (FiLM'd residual block, down, up, final block) eager == jit."""
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.standard_normal((B, T, 8)), jnp.float32)
    film = (jnp.asarray(rng.standard_normal((B, 16)), jnp.float32), jnp.asarray(rng.standard_normal((B, 16)), jnp.float32))
    res = tiny_params["down"]["level1"]["res0"]  # 8 -> 16, with a residual 1x1 conv
    blocks = {
        "res": (lambda p, v: unet._res_block(p, v, film, TINY, "xla"), res, x),
        "down": (lambda p, v: L.conv1d(p, v, stride=2, padding=1), tiny_params["down"]["level0"]["downsample"], x),
        "up": (lambda p, v: L.conv_transpose1d(p, v, stride=2, padding=1), tiny_params["up"]["level1"]["upsample"], x),
        "final": (lambda p, v: unet._conv_block(p, v, k=3, groups=8, impl="xla"), tiny_params["final"]["block"], x),
    }
    shapes = {"res": (B, T, 16), "down": (B, T // 2, 8), "up": (B, 2 * T, 8), "final": (B, T, 8)}
    for name, (fn, p, v) in blocks.items():
        eager = fn(p, v)
        assert eager.shape == shapes[name], name
        np.testing.assert_allclose(np.asarray(jax.jit(fn)(p, v)), np.asarray(eager), rtol=1e-5, atol=1e-5, err_msg=name)


def test_bfloat16_compute_keeps_float32_statistics(tiny_params):
    sample, ts, cond = _inputs(TINY)
    ref = np.asarray(_apply(tiny_params, TINY, sample, ts, cond))
    y = _apply(tiny_params, TINY, sample, ts, cond, compute_dtype="bfloat16")
    assert y.dtype == jnp.float32
    assert np.linalg.norm(np.asarray(y) - ref) <= 0.05 * np.linalg.norm(ref)
    jaxpr = jax.make_jaxpr(lambda p: unet.apply(p, TINY, sample, ts, cond, compute_dtype="bfloat16"))(tiny_params)
    convs = [e for e in jaxpr.eqns if e.primitive.name == "conv_general_dilated"]
    reductions = [e for e in jaxpr.eqns if e.primitive.name == "reduce_sum"]
    assert convs and all(v.aval.dtype == jnp.bfloat16 for e in convs for v in e.invars)
    assert reductions and all(v.aval.dtype == jnp.float32 for e in reductions for v in e.invars)


def test_xla_impl_has_no_activation_transposes(tiny_params):
    sample, ts, cond = _inputs(TINY)
    jaxpr = jax.make_jaxpr(lambda p: unet.apply(p, TINY, sample, ts, cond))(tiny_params)
    assert not [e for e in jaxpr.eqns if e.primitive.name == "transpose"]


def test_gradients_are_finite(tiny_params):
    """Residual block (FiLM, 1x1 residual conv) -> downsample -> upsample, differentiated under jit.
    (A whole-network gradient costs ~10 s of XLA:CPU compile; the trainer's tests cover it.)"""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.standard_normal((B, T, 8)), jnp.float32)
    film = tuple(jnp.asarray(rng.standard_normal((B, 16)), jnp.float32) for _ in range(2))
    p = {"res": tiny_params["down"]["level1"]["res0"], "down": tiny_params["down"]["level1"]["downsample"],
         "up": tiny_params["up"]["level0"]["upsample"]}

    def loss(p, x):
        h = unet._res_block(p["res"], x, film, TINY, "xla")
        h = L.conv_transpose1d(p["up"], L.conv1d(p["down"], h, stride=2, padding=1), stride=2, padding=1)
        return jnp.mean(h ** 2)

    grads = jax.jit(jax.grad(loss))(p, x)
    assert jax.tree_util.tree_structure(grads) == jax.tree_util.tree_structure(p)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
    assert float(jnp.abs(grads["res"]["film"]["w"]).sum()) == 0.0  # FiLM weights are not used by this loss
    assert float(jnp.abs(grads["res"]["conv0"]["conv"]["w"]).sum()) > 0


def test_second_index_embedding(tiny_params):
    two = dataclasses.replace(TINY, second_index_embedding=True)
    sample, ts, cond = _inputs(TINY)
    p2, cfg2 = unet.add_second_index_embedding(jax.random.key(5), tiny_params, TINY)
    assert cfg2 == two
    ref = np.asarray(_apply(tiny_params, TINY, sample, ts, cond))
    # Zero-initialised last layer: the warm-started network ignores timestep2 at first.
    np.testing.assert_allclose(np.asarray(_apply(p2, two, sample, ts, cond, jnp.array([3.0, 80.0]))), ref, atol=1e-6)
    fresh, _ = unet.add_second_index_embedding(jax.random.key(6), tiny_params, TINY, zero_init=False)
    a = _apply(fresh, two, sample, ts, cond, jnp.array([0.0, 0.0]))
    b = _apply(fresh, two, sample, ts, cond, jnp.array([50.0, 50.0]))
    assert float(jnp.abs(a - b).max()) > 1e-4
    with pytest.raises(ValueError, match="timestep2"):
        unet.apply(fresh, two, sample, ts, cond)
    with pytest.raises(ValueError, match="timestep2"):
        unet.apply(tiny_params, TINY, sample, ts, cond, timestep2=ts)
    with pytest.raises(ValueError, match="already has"):
        unet.add_second_index_embedding(jax.random.key(0), p2, cfg2)


# ----------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kwargs,field", [
    (dict(input_dim=0), "input_dim"),
    (dict(input_dim=3, global_cond_dim=-1), "global_cond_dim"),
    (dict(input_dim=3, diffusion_step_embed_dim=7), "diffusion_step_embed_dim"),
    (dict(input_dim=3, down_dims=()), "down_dims"),
    (dict(input_dim=3, down_dims=(256, 500)), r"down_dims\[1\]"),
    (dict(input_dim=3, down_dims=(12, 24), n_groups=4), r"down_dims\[0\].*8"),
    (dict(input_dim=3, kernel_size=4), "kernel_size"),
    (dict(input_dim=3, n_groups=0), "n_groups"),
    (dict(input_dim=3, cond_predict_scale=1), "cond_predict_scale"),
    (dict(input_dim=3, conv_impl="fft"), "conv_impl"),
    (dict(input_dim=3, compute_dtype="float16"), "compute_dtype"),
])
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        unet.UNetConfig(**kwargs)


def test_bad_inputs_raise(tiny_params):
    sample, ts, cond = _inputs(TINY)
    cases = [
        (dict(sample=sample[..., :2]), r"sample must have shape \[\?, \?, 3\]"),
        (dict(sample=sample[:, :6]), "multiple of 4"),
        (dict(sample=np.where(np.arange(3) == 1, np.nan, sample).astype(np.float32)), "sample must be finite"),
        (dict(global_cond=cond[:, :4]), r"global_cond must have shape \[2, 5\]"),
        (dict(global_cond=None), "global_cond .* is required"),
        (dict(timestep=np.zeros(3)), r"timestep must have shape \[2\]"),
    ]
    for override, msg in cases:
        args = {**dict(sample=sample, timestep=ts, global_cond=cond), **override}
        with pytest.raises(ValueError, match=msg):
            unet.apply(tiny_params, TINY, args["sample"], args["timestep"], args["global_cond"])
    with pytest.raises(ValueError, match="conv_impl"):
        unet.apply(tiny_params, TINY, sample, ts, cond, conv_impl="winograd")
    for bad in ("float16", "fp8", jnp.int32):
        with pytest.raises(ValueError, match="compute_dtype"):
            unet.apply(tiny_params, TINY, sample, ts, cond, compute_dtype=bad)
