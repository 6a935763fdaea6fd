"""AdamW against torch.optim.AdamW (float64, two lr groups, cosine LambdaLR), clipping, masks, schedules."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from secd_jax import optim


def _problem(dtype):
    """Two subtrees ("encoder", "gen") with a coupled quartic-plus-quadratic loss."""
    rng = np.random.default_rng(0)
    params = {
        "encoder": {"w": rng.normal(size=(3, 4)), "b": rng.normal(size=(4,))},
        "gen": {"w": rng.normal(size=(4, 2)), "b": rng.normal(size=(2,))},
    }
    params = jax.tree.map(lambda x: jnp.asarray(x, dtype), params)
    x = jnp.asarray(rng.normal(size=(8, 3)), dtype)
    y = jnp.asarray(rng.normal(size=(8, 2)), dtype)

    def loss(p):
        h = jnp.tanh(x @ p["encoder"]["w"] + p["encoder"]["b"])
        out = h @ p["gen"]["w"] + p["gen"]["b"]
        return jnp.mean((out - y) ** 2) + 0.01 * sum(jnp.sum(l**4) for l in jax.tree.leaves(p))

    return params, jax.jit(jax.grad(loss)), jax.jit(loss)


def _torch_params(params):
    return {
        k: {n: torch.tensor(np.asarray(v), dtype=torch.float64, requires_grad=True) for n, v in sub.items()}
        for k, sub in params.items()
    }


def _assert_tree_close(jax_tree, torch_tree, atol):
    for k, sub in jax_tree.items():
        for n, v in sub.items():
            np.testing.assert_allclose(np.asarray(v), torch_tree[k][n].detach().numpy(), rtol=0, atol=atol, err_msg=f"{k}/{n}")


def _run_against_torch(cfg, steps, warmup, grad_scale=1.0):
    params, grad_fn, _ = _problem(jnp.float64)
    tparams = _torch_params(params)
    lr_enc = dict(cfg.lr_groups).get("encoder", cfg.lr)
    topt = torch.optim.AdamW(
        [
            {"params": list(tparams["encoder"].values()), "lr": lr_enc},
            {"params": list(tparams["gen"].values()), "lr": cfg.lr},
        ],
        lr=cfg.lr,
        betas=cfg.betas,
        eps=cfg.eps,
        weight_decay=cfg.weight_decay,
    )
    sched = torch.optim.lr_scheduler.LambdaLR(
        topt,
        lambda s: s / max(1, warmup)
        if s < warmup
        else max(0.0, 0.5 * (1.0 + math.cos(math.pi * (s - warmup) / max(1, steps - warmup)))),
    )
    step_fn = jax.jit(
        lambda g, st, p: optim.update(g, st, p, cfg, optim.cosine_with_warmup(st.count, warmup, steps))
    )
    state = optim.init(params)
    for _ in range(steps):
        grads = jax.tree.map(lambda g: g * grad_scale, grad_fn(params))
        for k, sub in tparams.items():
            for n, t in sub.items():
                t.grad = torch.from_numpy(np.array(grads[k][n]))
        if cfg.clip_norm is not None:
            torch.nn.utils.clip_grad_norm_([t for sub in tparams.values() for t in sub.values()], cfg.clip_norm)
        topt.step()
        sched.step()
        params, state, info = step_fn(grads, state, params)
        _assert_tree_close(params, tparams, atol=1e-10)
    return params, state, tparams, topt


def test_matches_torch_adamw_groups_decay_cosine(x64):
    cfg = optim.AdamWConfig(
        lr=1e-2, betas=(0.9, 0.99), eps=1e-8, weight_decay=0.1, lr_groups={"encoder": 3e-3}
    )
    params, state, tparams, topt = _run_against_torch(cfg, steps=120, warmup=10)
    assert int(state.count) == 120
    # the moments agree too (same second-moment convention, eps outside the bias-corrected sqrt)
    for k, sub in tparams.items():
        for n, t in sub.items():
            st = topt.state[t]
            np.testing.assert_allclose(np.asarray(state.mu[k][n]), st["exp_avg"].numpy(), rtol=0, atol=1e-12)
            np.testing.assert_allclose(np.asarray(state.nu[k][n]), st["exp_avg_sq"].numpy(), rtol=0, atol=1e-12)
    # the run moved the parameters a lot, so the agreement is not trivial
    p0, _, _ = _problem(jnp.float64)
    assert float(optim.global_norm(jax.tree.map(lambda a, b: a - b, params, p0))) > 0.1


def test_matches_torch_with_clipping(x64):
    cfg = optim.AdamWConfig(lr=5e-3, weight_decay=0.01, clip_norm=0.5)
    _run_against_torch(cfg, steps=25, warmup=3, grad_scale=10.0)


def test_clip_by_global_norm_matches_torch(x64):
    rng = np.random.default_rng(1)
    tree = {"a": jnp.asarray(rng.normal(size=(5, 3))), "b": jnp.asarray(rng.normal(size=(7,)))}
    for max_norm in (0.3, 100.0):
        clipped, norm = optim.clip_by_global_norm(tree, max_norm)
        ts = [torch.tensor(np.asarray(tree[k]), requires_grad=True) for k in ("a", "b")]
        for t, k in zip(ts, ("a", "b")):
            t.grad = torch.tensor(np.asarray(tree[k]))
        tnorm = torch.nn.utils.clip_grad_norm_(ts, max_norm)
        assert float(norm) == pytest.approx(float(tnorm), rel=1e-14)
        for t, k in zip(ts, ("a", "b")):
            np.testing.assert_allclose(np.asarray(clipped[k]), t.grad.numpy(), rtol=1e-14)


def test_first_update_has_lr_zero_but_moments_move():
    params, grad_fn, _ = _problem(jnp.float32)
    cfg = optim.AdamWConfig(lr=1e-2, weight_decay=0.5)
    grads = grad_fn(params)
    update = jax.jit(optim.update, static_argnums=3)  # the config is hashable, so it can be a static argument
    new, state, info = update(grads, optim.init(params), params, cfg, optim.cosine_with_warmup(0, 5, 50))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), new, params)
    assert int(state.count) == 1
    assert float(optim.global_norm(state.mu)) > 0
    assert float(info["update_norm"]) == 0.0
    assert float(info["grad_norm"]) == pytest.approx(float(optim.global_norm(grads)))


def test_decay_masks():
    params = {"lin": {"w": jnp.ones((2, 2)), "bias": jnp.ones(2)}, "norm": {"scale": jnp.ones(2)}}
    zeros = jax.tree.map(jnp.zeros_like, params)  # zero grads: only the decoupled decay moves parameters
    state = optim.init(params)
    lr, wd = 0.1, 0.5

    def run(cfg, **kw):
        return optim.update(zeros, state, params, cfg, **kw)[0]

    every = run(optim.AdamWConfig(lr=lr, weight_decay=wd))
    jax.tree.map(lambda x: np.testing.assert_allclose(np.asarray(x), 1 - lr * wd, rtol=1e-6), every)

    by_pattern = run(optim.AdamWConfig(lr=lr, weight_decay=wd, no_decay=("bias", "norm/*")))
    np.testing.assert_allclose(np.asarray(by_pattern["lin"]["w"]), 1 - lr * wd, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(by_pattern["lin"]["bias"]), 1.0)
    np.testing.assert_array_equal(np.asarray(by_pattern["norm"]["scale"]), 1.0)

    cfg = optim.AdamWConfig(lr=lr, weight_decay=wd)
    by_pred = run(cfg, decay_mask=lambda path: not (path.endswith("bias") or path.startswith("norm")))
    by_tree = run(cfg, decay_mask={"lin": {"w": True, "bias": False}, "norm": {"scale": False}})
    for other in (by_pred, by_tree):
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), other, by_pattern)

    with pytest.raises(ValueError, match="decay_mask and AdamWConfig.no_decay"):
        run(optim.AdamWConfig(no_decay=("bias",)), decay_mask=lambda p: True)
    with pytest.raises(ValueError, match="decay_mask must have the same tree structure"):
        run(cfg, decay_mask={"lin": {"w": True}})


def test_lr_groups_longest_prefix_and_unknown_prefix():
    params = {"encoder": {"conv0": {"w": jnp.ones(1)}, "conv1": {"w": jnp.ones(1)}}, "gen": {"w": jnp.ones(1)}}
    cfg = optim.AdamWConfig(lr=1e-4, lr_groups={"encoder": 1e-5, "encoder/conv1": 2e-5})
    lrs = optim.leaf_learning_rates(params, cfg)
    assert lrs == {"encoder": {"conv0": {"w": 1e-5}, "conv1": {"w": 2e-5}}, "gen": {"w": 1e-4}}
    with pytest.raises(ValueError, match="match no parameter"):
        optim.leaf_learning_rates(params, optim.AdamWConfig(lr_groups={"encodr": 1e-5}))


def test_schedule_values_and_jit():
    W, N = 10, 110

    def ref(s):  # diffusers get_cosine_schedule_with_warmup, num_cycles=0.5
        if s < W:
            return s / max(1, W)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * 2 * 0.5 * (s - W) / max(1, N - W))))

    steps = jnp.arange(N + 1)
    got = np.asarray(jax.jit(lambda s: optim.cosine_with_warmup(s, W, N))(steps))
    np.testing.assert_allclose(got, [ref(int(s)) for s in steps], atol=1e-6)
    assert got[0] == 0.0 and got[W // 2] == pytest.approx(0.5) and got[W] == pytest.approx(1.0)
    assert got[(W + N) // 2] == pytest.approx(0.5, abs=1e-6) and got[N] == pytest.approx(0.0, abs=1e-7)
    assert float(optim.cosine_with_warmup(N + 37, W, N)) == pytest.approx(0.0, abs=1e-7)  # held at 0 past N
    assert float(optim.cosine_with_warmup(0, 0, N)) == 1.0  # no warmup: full lr from the start
    np.testing.assert_array_equal(np.asarray(optim.constant(steps)), 1.0)
    with pytest.raises(ValueError, match="warmup"):
        optim.cosine_with_warmup(0, -1, N)


def test_jit_equals_no_jit_and_structure_preserved():
    params, grad_fn, _ = _problem(jnp.float32)
    cfg = optim.AdamWConfig(lr=1e-2, weight_decay=0.1, lr_groups={"encoder": 1e-3}, clip_norm=1.0)
    state = optim.init(params)
    jitted = jax.jit(lambda g, s, p, scale: optim.update(g, s, p, cfg, scale))
    eager_state, jit_state, p_e, p_j = state, state, params, params
    for i in range(3):
        p_e, eager_state, info_e = optim.update(grad_fn(p_e), eager_state, p_e, cfg, 0.5)
        p_j, jit_state, info_j = jitted(grad_fn(p_j), jit_state, p_j, 0.5)
    assert jax.tree.structure(p_j) == jax.tree.structure(params)
    assert jax.tree.structure(jit_state.mu) == jax.tree.structure(params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), (p_e, eager_state), (p_j, jit_state))
    for k in ("grad_norm", "update_norm", "lr"):
        assert float(info_e[k]) == pytest.approx(float(info_j[k]), rel=1e-5)
    # the state is checkpointable: plain arrays under readable dict keys
    flat = jax.tree_util.tree_flatten_with_path(jit_state._asdict())[0]
    names = {jax.tree_util.keystr(path) for path, _ in flat}
    assert "['mu']['encoder']['w']" in names and "['count']" in names
    assert all(isinstance(leaf, jax.Array) for _, leaf in flat)


def test_tree_mismatch_raises():
    params = {"a": jnp.ones(2), "b": jnp.ones(3)}
    state = optim.init(params)
    with pytest.raises(ValueError, match="grads must have the same tree structure as params"):
        optim.update({"a": jnp.ones(2)}, state, params, optim.AdamWConfig())
    with pytest.raises(ValueError, match="state.mu must have the same tree structure"):
        optim.update(params, optim.init({"a": jnp.ones(2)}), params, optim.AdamWConfig())


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"lr": 0.0}, "AdamWConfig.lr"),
        ({"betas": (0.9, 1.0)}, r"AdamWConfig.betas\[1\]"),
        ({"betas": (0.9,)}, "AdamWConfig.betas"),
        ({"eps": 0.0}, "AdamWConfig.eps"),
        ({"weight_decay": -1e-3}, "AdamWConfig.weight_decay"),
        ({"clip_norm": 0.0}, "AdamWConfig.clip_norm"),
        ({"lr_groups": {"enc": -1.0}}, "AdamWConfig.lr_groups"),
        ({"no_decay": "bias"}, "AdamWConfig.no_decay"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        optim.AdamWConfig(**kwargs)


def test_config_is_hashable_for_static_jit():
    cfg = optim.AdamWConfig(lr_groups={"encoder": 1e-5})
    assert hash(cfg) == hash(optim.AdamWConfig(lr_groups=(("encoder", 1e-5),)))


def test_converges_on_quadratic():
    target = {"x": jnp.array([1.0, -2.0, 3.0]), "y": jnp.array([[0.5]])}
    params = jax.tree.map(jnp.zeros_like, target)
    cfg = optim.AdamWConfig(lr=0.05, betas=(0.9, 0.999), weight_decay=0.0)

    def body(carry, _):
        p, s = carry
        g = jax.tree.map(lambda a, t: a - t, p, target)  # grad of 0.5 |p - t|^2
        p, s, _ = optim.update(g, s, p, cfg, optim.cosine_with_warmup(s.count, 20, 600))
        return (p, s), None

    (params, _), _ = jax.jit(lambda c: jax.lax.scan(body, c, None, length=600))((params, optim.init(params)))
    jax.tree.map(lambda p, t: np.testing.assert_allclose(p, t, atol=1e-3), params, target)


def test_step_scalars_are_computed_once_in_the_compiled_update():
    """The cosine schedule and bias corrections feed every leaf's update but are computed once.

    Regression test: XLA copied them (and the NaN guard's per-leaf reduction) into every per-leaf
    fusion, which made the compiled training step 10x larger and its CPU compile twice as slow.
    """
    from secd_jax import _fusion

    params = {f"w{i}": jnp.full((3, i + 1), 0.5) for i in range(40)}
    cfg = optim.AdamWConfig(lr=1e-3)

    def step(p, s):
        return optim.update(p, s, p, cfg, optim.cosine_with_warmup(s.count, 2, 10))

    hlo = jax.jit(step).lower(params, optim.init(params)).compile().as_text()
    assert hlo.count(" cosine(") == 1
    assert hlo.count(" power(") <= 2
    # values are exact, inf and NaN included
    got = _fusion.computed_once(jnp.float32(1.5), jnp.float32(jnp.inf), jnp.float32(jnp.nan))
    assert float(got[0]) == 1.5 and np.isposinf(float(got[1])) and np.isnan(float(got[2]))
