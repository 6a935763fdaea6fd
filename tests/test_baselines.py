"""Baselines without training: the MeanFlow jvp target against finite differences, NFE counts and shapes of
every policy, the registry. (Schedule values and DDPM/DDIM steps: tests/test_schedules.py.)"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax.nn import unet
from secd_jax.policies import consistency, diffusion, flow, idp, meanflow, mip, onedp, registry
from secd_jax.policies.base import NetworkConfig

TINY = NetworkConfig(down_dims=(16, 32), embed_dim=16, n_groups=4)
ONE_LEVEL = NetworkConfig(down_dims=(16,), embed_dim=16, n_groups=4)  # fewer ops: cheaper compiles
OBS = {"state": (3,)}
DA = 2


# ----------------------------------------------------------------------------------------- MeanFlow
def test_meanflow_jvp_target_matches_finite_difference(x64):
    pol = meanflow.make(meanflow.MeanFlowConfig(network=ONE_LEVEL), OBS, DA)
    net = pol.backbone
    params = jax.tree.map(lambda x: x.astype(jnp.float64), pol.init(jax.random.PRNGKey(0)))
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    obs = jax.random.normal(k[0], (3, 2, 3), jnp.float64)
    z = jax.random.normal(k[1], (3, 16, DA), jnp.float64)
    v = jax.random.normal(k[2], (3, 16, DA), jnp.float64)
    t, r = jnp.array([0.9, 0.6, 0.3]), jnp.array([0.2, 0.6, 0.05])
    u, u_tgt = jax.jit(pol.internals["target"])(params, obs, z, t, r, v)
    cond = net.encode(params, obs)
    uf = jax.jit(lambda z_, t_, r_: net.apply(params, cond, z_, 100.0 * t_, 100.0 * r_))
    v_hat = 2.0 * v - uf(z, t, t)  # the fixed guidance weight 2
    h = 1e-7  # the index embedding sees 100 t: third derivatives ~1e6, so a small step keeps FD error ~1e-8
    dudt = (uf(z + h * v_hat, t + h, r) - uf(z - h * v_hat, t - h, r)) / (2 * h)
    expected = v_hat - (t - r)[:, None, None] * dudt
    np.testing.assert_allclose(np.asarray(u), np.asarray(uf(z, t, r)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(u_tgt), np.asarray(expected), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(u_tgt[1]), np.asarray(v_hat[1]), atol=1e-12)  # r = t: instantaneous


def test_meanflow_times_and_dispersive_loss():
    cfg = meanflow.MeanFlowConfig(network=TINY)
    t, r = meanflow.sample_times(jax.random.PRNGKey(0), 4000, cfg)
    assert np.all(np.asarray(t >= r)) and np.all((np.asarray(t) > 0) & (np.asarray(t) < 1))
    assert abs(float(jnp.mean(t == r)) - 0.5) < 0.03
    f = jax.random.normal(jax.random.PRNGKey(1), (5, 4, 3))
    d = np.sum((np.asarray(f).reshape(5, 1, -1) - np.asarray(f).reshape(1, 5, -1)) ** 2, -1) / 12
    np.testing.assert_allclose(meanflow.dispersive_loss(f), np.log(np.mean(np.exp(-d))), rtol=1e-5)
    same = jnp.ones((5, 4, 3))
    np.testing.assert_allclose(meanflow.dispersive_loss(same), 0.0, atol=1e-6)  # collapsed features: maximal
    assert cfg.levels == (0, 1) and meanflow.MeanFlowConfig(network=NetworkConfig()).levels == (1, 2)


# ----------------------------------------------------------------------------------------- surfaces
def _policies():
    edm_cfg = consistency.EDMConfig(network=TINY, num_inference_steps=3)
    dp_cfg = diffusion.DiffusionConfig(network=TINY, num_inference_steps=4)
    return {
        "dp-ddim4": (diffusion.make(dp_cfg, OBS, DA), 4),
        "dp-ddpm": (diffusion.make(diffusion.DiffusionConfig(network=TINY, sampler="ddpm"), OBS, DA), 100),
        "flow3": (flow.make(flow.FlowConfig(network=TINY, num_inference_steps=3), OBS, DA), 3),
        "mp1": (meanflow.make(meanflow.MeanFlowConfig(network=TINY), OBS, DA), 1),
        "edm": (consistency.make_teacher(edm_cfg, OBS, DA), 5),
        "cp1": (consistency.make(consistency.ConsistencyConfig(teacher=edm_cfg), OBS, DA), 1),
        "cp3": (consistency.make(consistency.ConsistencyConfig(teacher=edm_cfg, num_inference_steps=3), OBS, DA), 3),
        "onedp-s": (onedp.make(onedp.OneDPConfig(teacher=dp_cfg), OBS, DA), 1),
        "onedp-d": (onedp.make(onedp.OneDPConfig(variant="D", teacher=dp_cfg), OBS, DA), 1),
        "idp": (idp.make(idp.IDPConfig(network=TINY), OBS, DA), 1),
        "mip": (mip.make(mip.MIPConfig(network=TINY), OBS, DA), 2),
    }


POLICIES = _policies()


def _count_marked(jaxpr, name: str) -> int:
    """Calls of the nested jit `name` in a closed jaxpr, times the trip counts of enclosing scans."""
    total = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("jit", "pjit") and eqn.params.get("name") == name:
            total += 1
            continue
        if eqn.primitive.name == "while":
            inner = _count_marked(eqn.params["body_jaxpr"].jaxpr, name)
            assert inner == 0, "a network evaluation inside a while loop has no static trip count"
            continue
        mult = eqn.params.get("length", 1) if eqn.primitive.name == "scan" else 1
        subs = [v for v in eqn.params.values() if hasattr(v, "jaxpr") or hasattr(v, "eqns")]
        subs += [b for v in eqn.params.values() if isinstance(v, tuple) for b in v if hasattr(b, "jaxpr")]
        counts = [_count_marked(getattr(j, "jaxpr", j), name) for j in subs]
        if eqn.primitive.name == "cond":
            total += max(counts, default=0)
        else:
            total += mult * sum(counts)
    return total


@pytest.mark.parametrize("name", list(POLICIES))
def test_sample_shape_and_counted_nfe(name, monkeypatch):
    """Trace the sampler (as jit does) with every U-Net evaluation marked as a nested jit and count the
    marks, multiplying by the trip count of the enclosing scans (fori_loop with static bounds)."""
    pol, nfe = POLICIES[name]
    assert pol.nfe == nfe
    original = unet.apply_features

    def counting(params, cfg, sample, *args, **kwargs):
        def nfe_marker(p, x, rest):
            return original(p, cfg, x, *rest, **kwargs)

        return jax.jit(nfe_marker)(params, sample, args)

    monkeypatch.setattr(unet, "apply_features", counting)
    params = jax.eval_shape(pol.init, jax.random.PRNGKey(0))
    obs = jax.ShapeDtypeStruct((2, 2, 3), jnp.float32)
    closed = jax.make_jaxpr(pol.sample_fn)(params, obs, jax.random.PRNGKey(2))
    assert _count_marked(closed.jaxpr, "nfe_marker") == nfe
    shapes = jax.eval_shape(pol.sample_fn, params, obs, jax.random.PRNGKey(2))
    assert shapes.shape == (2, 16, DA) and shapes.dtype == jnp.float32


def test_sampler_overrides_and_warm_starts():
    dp, _ = POLICIES["dp-ddim4"]
    params = jax.eval_shape(dp.init, jax.random.PRNGKey(0))
    obs = jnp.zeros((2, 2, 3))
    one = jax.eval_shape(lambda p: dp.sample_fn(p, obs, jax.random.PRNGKey(0), num_steps=1), params)
    assert one.shape == (2, 16, DA)
    with pytest.raises(ValueError, match="sampler must be one of"):
        dp.sample_fn(params, obs, jax.random.PRNGKey(0), sampler="euler")
    # OneDP copies the teacher into generator and psi; CP's zero-initialised s-embedding computes the teacher
    dp_cfg = diffusion.DiffusionConfig(network=ONE_LEVEL)
    teacher = jax.jit(diffusion.make(dp_cfg, OBS, DA).init)(jax.random.PRNGKey(0))
    od = onedp.make(onedp.OneDPConfig(teacher=dp_cfg), OBS, DA, teacher_params=teacher)
    p = od.init(jax.random.PRNGKey(5))
    assert set(p) == {"generator", "psi"}
    for sub in ("generator", "psi"):
        jax.tree.map(np.testing.assert_array_equal, p[sub], teacher)
    edm_cfg = consistency.EDMConfig(network=ONE_LEVEL)
    edm = consistency.make_teacher(edm_cfg, OBS, DA)
    tp = jax.jit(edm.init)(jax.random.PRNGKey(3))
    cp = consistency.make(consistency.ConsistencyConfig(teacher=edm_cfg), OBS, DA, teacher_params=tp)
    x = jax.random.normal(jax.random.PRNGKey(6), (2, 16, DA))
    sig, s = jnp.full((2,), 3.0), jnp.full((2,), 0.5)

    @jax.jit
    def both(tp):
        sp = cp.init(jax.random.PRNGKey(4))
        cond = edm.backbone.encode(tp, obs)
        return edm.internals["denoise"](tp, cond, x, sig), cp.internals["G"](sp, cond, x, sig, s)

    d_teacher, g = both(tp)
    ratio = (s / sig)[:, None, None]
    np.testing.assert_allclose(g, ratio * x + (1 - ratio) * d_teacher, rtol=1e-5, atol=1e-6)


def test_distillation_needs_a_teacher():
    batch = {"obs": jnp.zeros((2, 2, 3)), "actions": jnp.zeros((2, 16, DA))}
    for name in ("onedp-s", "cp1"):
        pol, _ = POLICIES[name]
        with pytest.raises(ValueError, match="teacher_params"):
            jax.eval_shape(pol.loss_fn, jax.eval_shape(pol.init, jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(0))


def test_karras_sigmas():
    sig = consistency.karras_sigmas(consistency.EDMConfig())
    assert sig.shape == (80,) and sig[0] == pytest.approx(80.0) and sig[-1] == pytest.approx(0.02)
    assert np.all(np.diff(sig) < 0)


# ----------------------------------------------------------------------------------------- registry
def test_registry_names_and_defaults():
    assert set(registry.POLICY_NAMES) >= {"secd", "dp", "flow", "onedp", "cp", "mp1", "idp", "mip"}
    assert registry.teacher_name("onedp") == "dp" and registry.teacher_name("cp") == "edm"
    assert registry.teacher_name("flow") is None
    like = registry.default_config("secd")
    like = registry.apply_overrides(like, {"network": {"down_dims": (16, 32), "embed_dim": 16, "n_groups": 4}})
    dp_cfg = registry.default_config("dp", like=like)
    assert dp_cfg.network == like.network and dp_cfg.horizon == 16
    assert registry.default_config("onedp", like=like).teacher.network == like.network
    for name in registry.POLICY_NAMES:
        cfg = registry.default_config(name, like=like)
        assert isinstance(cfg, registry.config_classes())
        pol = registry.make_policy(name, cfg, OBS, DA)
        assert pol.horizon == 16 and pol.action_dim == DA and pol.nfe >= 1
    pol = registry.make_policy("dp", None, OBS, DA, num_inference_steps=8, network=TINY)
    assert pol.nfe == 8
    assert registry.make_policy("cp", None, OBS, DA, **{"teacher.network": TINY}).cfg.network == TINY
    with pytest.raises(ValueError, match="unknown policy"):
        registry.make_policy("nope", None, OBS, DA)
    assert registry.make_policy("idp", None, OBS, DA, network=TINY).nfe == 1
    assert registry.make_policy("mip", None, OBS, DA, network=TINY).nfe == 2
    with pytest.raises(ValueError, match="has no field 'steps'"):
        registry.make_policy("flow", None, OBS, DA, steps=3)
    with pytest.raises(ValueError, match="not distilled"):
        registry.make_policy("flow", None, OBS, DA, teacher_params={})


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: diffusion.DiffusionConfig(sampler="euler"), "sampler must be one of"),
        (lambda: diffusion.DiffusionConfig(num_inference_steps=101), "num_inference_steps must be <= 100"),
        (lambda: flow.FlowConfig(num_inference_steps=0), "num_inference_steps must be >= 1"),
        (lambda: meanflow.MeanFlowConfig(equal_fraction=1.5), "equal_fraction must lie in"),
        (lambda: consistency.EDMConfig(sigma_max=0.01), "sigma_max must lie in"),
        (lambda: onedp.OneDPConfig(variant="X"), "variant must be one of"),
        (lambda: onedp.OneDPConfig(k_min=50, k_max=10), "k_max must be >= 50"),
        (lambda: flow.FlowConfig(horizon=18), "horizon must be divisible by 4"),
    ],
)
def test_bad_configs(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def _with_secd():
    from secd_jax.policies import secd

    return dict(POLICIES, **{f"secd-{v}": (secd.make(secd.SECDConfig(variant=v, network=TINY), OBS, DA), 1) for v in "AD"})


@pytest.mark.parametrize("name", list(_with_secd()))
def test_every_family_plans_through_the_evaluator(name):
    """evaluate.policy_planner used to pass return_clock=True to every family: dp, flow, mp1, edm, cp and
    onedp raised TypeError when traced. Only methods with a clock return one."""
    from secd_jax import evaluate, normalizer

    pol, _ = _with_secd()[name]
    assert pol.has_clock == (name == "secd-D")
    params = jax.eval_shape(pol.init, jax.random.PRNGKey(0))
    ident = lambda d: normalizer.fit(np.stack([-np.ones(d), np.ones(d)]))
    plan = evaluate.policy_planner(pol, ident(3), ident(DA))
    chunk, phi = jax.eval_shape(plan, params, jax.ShapeDtypeStruct((2, 3), jnp.float32), None, jax.random.PRNGKey(1))
    assert chunk.shape == (16, DA)
    assert (phi is not None) == pol.has_clock
    if pol.has_clock:
        assert phi.shape == (16,)


def test_selecting_a_method_applies_its_own_training_defaults():
    """OneDP trains with the paper's optimiser (Adam b1 0, lr 2e-5, generator 1e-6, no decay) unless the
    user overrides it; `onedp.train_config` used to exist and was never used by the CLI."""
    from secd_jax import config as config_lib
    from secd_jax.policies import onedp

    cfg = config_lib.apply_overrides(config_lib.preset("cup_place"), ["policy_name=onedp"])
    assert cfg.train.lr == 2e-5 and cfg.train.betas == (0.0, 0.999) and cfg.train.weight_decay == 0.0
    assert dict(cfg.train.lr_groups) == {"generator": 1e-6} and registry.train_defaults("onedp") == onedp.TRAIN_DEFAULTS
    assert cfg.train.steps == 8000  # the preset's fields the method does not set stay
    cfg = config_lib.apply_overrides(config_lib.preset("cup_place"), ["train.lr=3e-5", "policy_name=onedp"])
    assert cfg.train.lr == 3e-5  # the user's value wins, wherever it stands
    assert config_lib.apply_overrides(config_lib.preset("cup_place"), ["policy_name=dp"]).train == config_lib.preset("cup_place").train


def test_backbone_overrides_reach_a_distilled_methods_teacher_config():
    """`policy.network.*` used to fail for cp / onedp ('unknown config key'): their backbone lives in
    policy.teacher. The same override now means the same backbone for every method."""
    from secd_jax import config as config_lib

    for name in ("onedp", "cp"):
        cfg = config_lib.apply_overrides(config_lib.preset("quickstart"),
                                         [f"policy_name={name}", "policy.network.down_dims=[8,16]", "policy.n_obs_steps=3"])
        assert cfg.policy.teacher.network.down_dims == (8, 16) and cfg.policy.network.down_dims == (8, 16)
        assert cfg.policy.n_obs_steps == 3
    with pytest.raises(ValueError, match="unknown config key 'policy.t_init2'"):
        config_lib.apply_overrides(config_lib.preset("quickstart"), ["policy_name=onedp", "policy.t_init2=3"])


# ----------------------------------------------------------------------------------------- shared pieces
FAMILY_CONFIGS = (diffusion.DiffusionConfig, flow.FlowConfig, meanflow.MeanFlowConfig, consistency.EDMConfig,
                  idp.IDPConfig, mip.MIPConfig)


def test_every_family_config_shares_the_backbone_fields_and_their_checks():
    from secd_jax.policies import base, secd

    for cls in FAMILY_CONFIGS + (secd.SECDConfig,):
        assert issubclass(cls, base.BackboneFields)
        assert [f.name for f in dataclasses.fields(cls)][:3] == list(base.BACKBONE_FIELDS)
        with pytest.raises(ValueError, match=f"{cls.__name__}.network must be a NetworkConfig"):
            cls(network={"down_dims": (16, 32)})
        with pytest.raises(ValueError, match=f"{cls.__name__}.horizon must be divisible by 4"):
            cls(horizon=18)
        with pytest.raises(ValueError, match=f"{cls.__name__}.n_obs_steps must be >= 1"):
            cls(n_obs_steps=0)
    for cls, teacher in ((consistency.ConsistencyConfig, consistency.EDMConfig), (onedp.OneDPConfig, diffusion.DiffusionConfig)):
        assert issubclass(cls, base.Distilled) and not issubclass(cls, base.BackboneFields)
        cfg = base.replace_backbone(cls(), horizon=8, network=TINY)
        assert cfg.teacher == teacher(horizon=8, network=TINY) and (cfg.horizon, cfg.network) == (8, TINY)
        assert base.backbone_config(cfg) is cfg.teacher
    for name in registry.POLICY_NAMES:
        fam = registry.family(name)
        assert (fam.teacher is None) == issubclass(fam.config_cls, base.BackboneFields)
    with pytest.raises(ValueError, match="not backbone fields"):
        base.replace_backbone(flow.FlowConfig(), num_inference_steps=3)
    with pytest.raises(ValueError, match="not a policy config"):
        base.backbone_config(TINY)
    with pytest.raises(ValueError, match="a teacher family goes with a `Distilled` config"):
        registry.Family("x", flow.FlowConfig, flow.make, teacher="dp")


def test_policy_named_fields():
    """`Policy.extras` (an untyped dict) became named fields: backbone, generate, lr_groups, internals."""
    from secd_jax.policies import backbone, base

    for name, (pol, _) in POLICIES.items():
        assert isinstance(pol.backbone, backbone.Backbone) and pol.encoder_cfg == pol.backbone.enc_cfg
        assert (pol.horizon, pol.n_obs_steps) == (pol.cfg.horizon, pol.cfg.n_obs_steps)
        assert set(pol.internals) <= set(base.Policy.INTERNALS)
        assert (pol.generate is not None) == name.startswith("onedp")
        assert dict(pol.lr_groups) == ({"generator": 1e-6} if name.startswith("onedp") else {})
    assert set(POLICIES["dp-ddim4"][0].internals) == {"schedule"} and set(POLICIES["mp1"][0].internals) == {"target"}
    assert set(POLICIES["edm"][0].internals) == {"denoise"} and set(POLICIES["cp1"][0].internals) == {"G"}
    assert set(POLICIES["idp"][0].internals) == {"geometry"} and not POLICIES["mip"][0].internals
    assert dict(POLICIES["onedp-s"][0].lr_groups) == dict(onedp.TRAIN_DEFAULTS["lr_groups"])
    pol = POLICIES["flow3"][0]
    with pytest.raises(ValueError, match="not documented in Policy.INTERNALS"):
        base.Policy.create("x", pol.cfg, pol.obs_spec, DA, nfe=1, loss_fn=pol.loss_fn, sample_fn=pol.sample_fn,
                           backbone=pol.backbone, internals={"extra": None})
    with pytest.raises(ValueError, match="needs init_fn and encoder_cfg"):
        base.Policy.create("x", pol.cfg, pol.obs_spec, DA, nfe=1, loss_fn=pol.loss_fn, sample_fn=pol.sample_fn)


def test_policies_do_not_import_the_trainer():
    """A policy module sits below the trainer: onedp's optimiser defaults are plain TrainConfig fields."""
    import ast
    import pathlib

    from secd_jax import policies

    for path in pathlib.Path(policies.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            assert not any(n.startswith(("secd_jax.train", "secd_jax.experiment", "secd_jax.cli")) for n in names), path.name
