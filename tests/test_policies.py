"""The SECD policy surface: variants A-D, heads, one-NFE sampling, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import clock, decoder
from secd_jax.nn import unet
from secd_jax.policies import NetworkConfig, SECDConfig, secd

TINY = NetworkConfig(down_dims=(16, 32), embed_dim=16, n_groups=4)
OBS = {"state": (5,)}


def _policy(variant, **kw):
    return secd.make(SECDConfig(variant=variant, num_candidates=3, network=TINY, **kw), OBS, 3)


def _batch(b=4, h=16):
    obs = jax.random.normal(jax.random.PRNGKey(0), (b, 2, 5))
    actions = jnp.cumsum(jax.random.normal(jax.random.PRNGKey(1), (b, h, 3)) * 0.1, axis=1)
    return {"obs": obs, "actions": actions}


@pytest.fixture(scope="module")
def policies():
    return {v: _policy(v) for v in "ABCD"}


@pytest.fixture(scope="module")
def params(policies):
    return {v: jax.jit(p.init)(jax.random.PRNGKey(7)) for v, p in policies.items()}


def _generate(pol):
    return jax.jit(pol.generate)


def test_full_size_parameter_counts_match_dp_and_c_equals_d():
    shapes = {}
    for v in "ACD":
        pol = secd.make(SECDConfig(variant=v), {"state": (23,)}, 10)
        shapes[v] = jax.eval_shape(pol.init, jax.random.PRNGKey(0))
    count = lambda t: sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(t))
    assert count(shapes["A"]) == 65_883_658  # DP's ConditionalUnet1D at Da 10, G 46
    assert count(shapes["C"]) == count(shapes["D"])
    # the heads replace DP's 1x1 output conv: curve head (256 -> Da) has the same size, clock adds 257
    assert count(shapes["D"]) == 65_883_658 + 257


def test_zero_init_heads_give_uniform_clock_and_zero_curve(policies, params):
    out = _generate(policies["D"])(params["D"], _batch()["obs"], jnp.ones((4, 3, 16, 3)))
    np.testing.assert_array_equal(out["coeffs"], 0.0)
    np.testing.assert_allclose(out["phi"], np.broadcast_to(clock.uniform_nodes(16), (4, 3, 16)), atol=1e-6)
    np.testing.assert_allclose(out["actions"], 0.0, atol=0)


def test_sample_shapes_one_nfe_and_clock(policies, params):
    obs = _batch()["obs"]
    for v, pol in policies.items():
        assert pol.nfe == 1
        a, phi = pol.sample(params[v], obs, jax.random.PRNGKey(3), return_clock=True)
        assert a.shape == (4, 16, 3) and phi.shape == (4, 16)
        assert np.all(np.isfinite(a))


def test_sample_makes_exactly_one_network_evaluation(policies, params):
    calls = []
    original = unet.apply_features

    def counting(*args, **kwargs):
        calls.append(args[2].shape)
        return original(*args, **kwargs)

    unet.apply_features = counting
    try:
        jax.make_jaxpr(lambda p, o, k: policies["D"].sample_fn(p, o, k))(params["D"], _batch()["obs"], jax.random.PRNGKey(0))
    finally:
        unet.apply_features = original
    assert calls == [(4, 16, 3)]  # one call, one latent per observation


def test_decoded_actions_follow_the_heads(policies, params):
    """Perturbed heads: the policy's actions equal decode(coeffs, logits) of its own head outputs."""
    p = jax.tree.map(lambda x: x, params["D"])
    key = jax.random.PRNGKey(11)
    p["heads"] = jax.tree.map(lambda x: jax.random.normal(key, x.shape) * 0.3, p["heads"])
    out = _generate(policies["D"])(p, _batch()["obs"], jax.random.normal(key, (4, 3, 16, 3)))
    np.testing.assert_allclose(out["actions"], decoder.decode(out["coeffs"], out["logits"], 1e-4), rtol=1e-5, atol=1e-5)
    assert float(jnp.std(out["phi"][..., 1:-1] - clock.uniform_nodes(16)[1:-1])) > 1e-4  # clock moved


def test_latent_scale_scales_the_sampled_latent_only(policies, params):
    """latent_scale = 0 samples the generator at z = 0 for every key; 0.5 samples it at 0.5 z; the
    training loss does not depend on it."""
    p = jax.tree.map(lambda x: x, params["D"])
    key = jax.random.PRNGKey(3)
    p["heads"] = jax.tree.map(lambda x: jax.random.normal(key, x.shape) * 0.3, p["heads"])  # latent-dependent output
    obs = _batch()["obs"]
    half, zero = _policy("D", latent_scale=0.5), _policy("D", latent_scale=0.0)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    a1, a2 = zero.sample(p, obs, k1), zero.sample(p, obs, k2)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_allclose(a1, _generate(zero)(p, obs, jnp.zeros((4, 1, 16, 3)))["actions"][:, 0], atol=1e-6)
    assert float(jnp.abs(policies["D"].sample(p, obs, k1) - a1).max()) > 1e-3  # the default draws z ~ N(0, I)
    z = jax.random.normal(k1, (4, 1, 16, 3))
    np.testing.assert_allclose(half.sample(p, obs, k1), _generate(half)(p, obs, 0.5 * z)["actions"][:, 0], atol=1e-5)
    batch = _batch()
    np.testing.assert_allclose(zero.loss(p, batch, k1)[0], policies["D"].loss(p, batch, k1)[0], rtol=1e-6)


def test_a_zero_curve_head_starts_every_latent_at_the_same_chunk_and_the_default_init_does_not():
    """The paper's zero-initialised curve head gives all K candidates of an observation the same initial
    chunk (zero spread, so the drifting field starts collapsed); curve_head_init='default' spreads them
    from the first step. At paper size on Cup Place that was 0.923 against 0.998
    (experiments/results/cup_place_3seeds_gpu_h200.json). The clock head stays zero (uniform clock)."""
    obs, z = _batch()["obs"], jax.random.normal(jax.random.PRNGKey(5), (4, 3, 16, 3))
    spreads = {}
    for init in ("zero", "default"):
        pol = _policy("D", curve_head_init=init)
        p = pol.init(jax.random.PRNGKey(0))
        out = _generate(pol)(p, obs, z)
        spreads[init] = float(jnp.std(out["actions"], axis=1).mean())  # across the K candidates
        np.testing.assert_allclose(out["phi"], jnp.broadcast_to(clock.uniform_nodes(16), (4, 3, 16)), atol=1e-6)
        assert not np.any(np.asarray(p["heads"]["clock"]["w"]))
    assert spreads["zero"] == 0.0 and spreads["default"] > 1e-2, spreads


def test_l_not_equal_h_resamples_the_curve():
    pol = secd.make(SECDConfig(variant="D", num_knots=6, num_candidates=2, network=TINY), OBS, 3)
    p = pol.init(jax.random.PRNGKey(0))
    out = _generate(pol)(p, _batch()["obs"], jnp.zeros((4, 2, 16, 3)))
    assert out["coeffs"].shape == (4, 2, 6, 3) and out["actions"].shape == (4, 2, 16, 3)


def test_loss_variants_switch_terms(policies, params):
    batch = _batch()
    metrics = {v: pol.loss(params[v], batch, jax.random.PRNGKey(5))[1] for v, pol in policies.items()}  # jitted
    for v in "AC":
        assert float(metrics[v]["clock_loss"]) == 0.0 and float(metrics[v]["curve_loss"]) == 0.0
    assert float(metrics["B"]["curve_loss"]) > 0 and float(metrics["B"]["clock_loss"]) == 0.0
    assert float(metrics["D"]["curve_loss"]) > 0
    np.testing.assert_allclose(
        metrics["D"]["loss"], metrics["D"]["drift_loss"] + metrics["D"]["clock_loss"] + metrics["D"]["curve_loss"], rtol=1e-6
    )


def test_loss_gradients_reach_every_head(policies, params):
    g = jax.jit(jax.grad(lambda p: policies["D"].loss_fn(p, _batch(), jax.random.PRNGKey(1))[0]))(params["D"])
    assert float(jnp.abs(g["heads"]["curve"]["w"]).sum()) > 0
    assert float(jnp.abs(g["heads"]["clock"]["w"]).sum()) > 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(horizon=17), "horizon must be divisible by 2"),
        (dict(num_knots=1), "num_knots must be >= 2"),
        (dict(variant="E"), "variant must be one of"),
        (dict(eps=0.5), "eps must lie in"),
        (dict(num_candidates=0), "num_candidates must be >= 1"),
        (dict(latent_scale=-0.5), "latent_scale must lie in"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SECDConfig(network=TINY, **kwargs)


def test_full_size_horizon_must_be_divisible_by_4():
    with pytest.raises(ValueError, match="divisible by 4"):
        SECDConfig(horizon=18)


@pytest.mark.parametrize(
    "obs, match",
    [
        (np.zeros((4, 2, 6), np.float32), r"obs\['state'\] must have shape"),
        (np.zeros((4, 5), np.float32), r"obs\['state'\] must have shape"),
        (np.zeros((4, 2, 5), np.int32), "must be a float array"),
        (np.full((4, 2, 5), np.nan, np.float32), "must be finite"),
    ],
)
def test_bad_observations_raise_before_compiling(policies, params, obs, match):
    with pytest.raises(ValueError, match=match):
        policies["D"].sample(params["D"], obs, jax.random.PRNGKey(0))


def test_bad_batch_raises(policies, params):
    batch = _batch()
    with pytest.raises(ValueError, match=r"batch\['actions'\] must have shape"):
        policies["D"].loss(params["D"], {"obs": batch["obs"], "actions": batch["actions"][:, :8]}, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="must be finite"):
        policies["D"].loss(params["D"], {"obs": batch["obs"], "actions": batch["actions"] * np.nan}, jax.random.PRNGKey(0))


def test_named_policy_fields(policies):
    """SECD exposes its one-call generator as `Policy.generate`; it has no `Backbone` (its U-Net feeds heads)."""
    for v, pol in policies.items():
        assert pol.generate is not None and pol.backbone is None and not pol.internals and not pol.lr_groups
        assert pol.has_clock == (v in "CD") and (pol.horizon, pol.n_obs_steps) == (16, 2)


def test_auto_convolutions_are_im2col_on_every_backend(monkeypatch):
    """'auto' picks im2col on the GPU too: it was the faster there at batch-1 sampling and in training,
    one seed or four vmapped (benchmarks/results/policy_gpu_h100.json, seeds_conv_impl_gpu_h100.json);
    an explicit choice is kept."""
    import jax

    from secd_jax.policies import NetworkConfig

    for backend in ("cpu", "gpu", "tpu"):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        assert NetworkConfig().resolved_conv_impl() == "im2col"
        assert NetworkConfig(conv_impl="xla").resolved_conv_impl() == "xla"
