"""PyTorch state_dict conversion of DP's ConditionalUnet1D (secd_jax.nn.torch_convert): the name layout
covers the parameter tree, both directions round-trip (our tree, and a PyTorch reference model's
state_dict loaded back strictly), errors name the offending key, two-index configs are refused.
Forward parity of the converted weights is tested in tests/test_unet.py."""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib

import jax
import numpy as np
import pytest
import torch

from secd_jax.nn import torch_convert, unet

ROOT = pathlib.Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("torch_unet", ROOT / "benchmarks" / "torch_unet.py")
torch_unet = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(torch_unet)

TINY = unet.UNetConfig(input_dim=3, global_cond_dim=5, diffusion_step_embed_dim=16, down_dims=(8, 16, 16),
                       kernel_size=3, n_groups=4)

# The corners of DP's knobs that tests/test_unet.py checks for forward parity: shift-only FiLM / kernel 3 /
# 4 groups / 3 levels, and a single level (no up path) without a global condition.
_TORCH_CASES = [
    dict(input_dim=3, global_cond_dim=5, diffusion_step_embed_dim=16, down_dims=(8, 16, 16), kernel_size=3,
         n_groups=4, cond_predict_scale=False),
    dict(input_dim=2, global_cond_dim=None, diffusion_step_embed_dim=8, down_dims=(16,), kernel_size=5,
         n_groups=2, cond_predict_scale=True),
]


@pytest.fixture(scope="module")
def tiny_params():
    return jax.jit(unet.init, static_argnums=1)(jax.random.key(0), TINY)


def test_layout_names_every_leaf_once():
    """Every leaf of DP's tree has exactly one DP state_dict name."""
    layout = torch_convert._torch_layout(TINY)
    assert len(layout) == len(jax.tree_util.tree_leaves(unet.param_shapes(TINY)))


@pytest.mark.parametrize("case", range(len(_TORCH_CASES)))
def test_torch_state_dict_round_trip_loads_strictly(x64, case):
    """DP's state_dict -> our tree -> DP's state_dict loads strictly into the torch model, unchanged."""
    kw = _TORCH_CASES[case]
    torch.manual_seed(case)
    model = torch_unet.ConditionalUnet1D(**kw).double()
    cfg = unet.UNetConfig(**kw)
    ref = {k: v.numpy().copy() for k, v in model.state_dict().items()}
    params = torch_convert.from_torch_state_dict(model.state_dict(), cfg)
    sd = torch_convert.to_torch_state_dict(params, cfg)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in sd.items()}, strict=True)
    assert sd.keys() == ref.keys()
    for k in ref:
        np.testing.assert_array_equal(sd[k], ref[k], err_msg=k)


def test_second_index_embedding_is_refused(tiny_params):
    two = dataclasses.replace(TINY, second_index_embedding=True)
    with pytest.raises(ValueError, match="second index embedding"):
        torch_convert.from_torch_state_dict({}, two)
    with pytest.raises(ValueError, match="second index embedding"):
        torch_convert.to_torch_state_dict(tiny_params, two)


def test_from_torch_state_dict_errors_name_the_key(tiny_params):
    sd = torch_convert.to_torch_state_dict(tiny_params, TINY)
    back = torch_convert.from_torch_state_dict(sd, TINY)
    assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(tiny_params)
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(tiny_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    missing = dict(sd)
    del missing["mid_modules.1.cond_encoder.1.bias"]
    with pytest.raises(ValueError, match=r"missing key.*mid_modules\.1\.cond_encoder\.1\.bias"):
        torch_convert.from_torch_state_dict(missing, TINY)
    extra = {**sd, "local_cond_encoder.0.weight": np.zeros(3)}
    with pytest.raises(ValueError, match=r"unexpected key.*local_cond_encoder\.0\.weight"):
        torch_convert.from_torch_state_dict(extra, TINY)
    bad = {**sd, "up_modules.0.2.conv.weight": np.zeros((16, 16, 3))}
    with pytest.raises(ValueError, match=r"'up_modules\.0\.2\.conv\.weight' has shape \(16, 16, 3\), expected \(16, 16, 4\)"):
        torch_convert.from_torch_state_dict(bad, TINY)
    transposed = {**sd, "diffusion_step_encoder.1.weight": sd["diffusion_step_encoder.1.weight"].T}
    with pytest.raises(ValueError, match=r"diffusion_step_encoder\.1\.weight"):
        torch_convert.from_torch_state_dict(transposed, TINY)
