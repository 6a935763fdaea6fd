"""PyTorch state_dict conversion for DP's ConditionalUnet1D (`secd_jax.nn.unet`), both ways.

`from_torch_state_dict` builds our parameter tree (see `unet.param_specs`) from a Diffusion Policy
ConditionalUnet1D state_dict (DP's module names, PyTorch shapes; numpy arrays or torch tensors, duck-typed
so secd_jax never imports torch); `to_torch_state_dict` is its inverse and returns numpy arrays that
`model.load_state_dict(..., strict=True)` accepts (benchmarks/torch_unet.py is such a model).

Layouts (ours channels-last, PyTorch's channels-first):
  Linear           ours w [in, out]     <-> torch weight [out, in]
  Conv1d           ours w [k, in, out]  <-> torch weight [out, in, k]
  ConvTranspose1d  ours w [k, in, out]  <-> torch weight [in, out, k]
  biases, GroupNorm scale / bias: [C] both ways.
DP's network has one index embedding: configs with second_index_embedding=True are refused both ways.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax.numpy as jnp
import numpy as np

from secd_jax.nn import unet

Params = dict


def _torch_layout(cfg: unet.UNetConfig) -> dict[str, tuple[tuple[str, ...], str]]:
    """DP state_dict name -> (our param path, kind); kind in {'linear', 'conv', 'convT', 'vec'}."""
    out: dict[str, tuple[tuple[str, ...], str]] = {}

    def lin(tname: str, path: tuple[str, ...]) -> None:
        out[f"{tname}.weight"] = (path + ("w",), "linear")
        out[f"{tname}.bias"] = (path + ("b",), "vec")

    def conv(tname: str, path: tuple[str, ...], kind: str = "conv") -> None:
        out[f"{tname}.weight"] = (path + ("w",), kind)
        out[f"{tname}.bias"] = (path + ("b",), "vec")

    def block(tname: str, path: tuple[str, ...]) -> None:
        conv(f"{tname}.block.0", path + ("conv",))
        out[f"{tname}.block.1.weight"] = (path + ("norm", "scale"), "vec")
        out[f"{tname}.block.1.bias"] = (path + ("norm", "bias"), "vec")

    lin("diffusion_step_encoder.1", ("step_encoder", "linear0"))
    lin("diffusion_step_encoder.3", ("step_encoder", "linear1"))
    n = len(cfg.down_dims)
    for path, ci, co in unet._res_specs(cfg):
        if path[0] == "mid":
            t = f"mid_modules.{path[1][3:]}"
        else:
            t = f"{path[0]}_modules.{path[1][5:]}.{path[2][3:]}"
        block(f"{t}.blocks.0", path + ("conv0",))
        block(f"{t}.blocks.1", path + ("conv1",))
        lin(f"{t}.cond_encoder.1", path + ("film",))
        if ci != co:
            conv(f"{t}.residual_conv", path + ("residual",))
    for l in range(n - 1):
        conv(f"down_modules.{l}.2.conv", ("down", f"level{l}", "downsample"))
        conv(f"up_modules.{l}.2.conv", ("up", f"level{l}", "upsample"), "convT")
    block("final_conv.0", ("final", "block"))
    conv("final_conv.1", ("final", "out"))
    return out


def _to_torch_shape(shape: tuple[int, ...], kind: str) -> tuple[int, ...]:
    if kind == "linear":
        return (shape[1], shape[0])
    if kind == "conv":  # ours [k, in, out] -> torch [out, in, k]
        return (shape[2], shape[1], shape[0])
    if kind == "convT":  # ours [k, in, out] -> torch [in, out, k]
        return (shape[1], shape[2], shape[0])
    return tuple(shape)


def _from_torch(a: np.ndarray, kind: str) -> np.ndarray:
    if kind == "linear":
        return a.T
    if kind == "conv":
        return np.transpose(a, (2, 1, 0))
    if kind == "convT":
        return np.transpose(a, (2, 0, 1))
    return a


def _to_numpy(v: Any) -> np.ndarray:
    if hasattr(v, "detach"):  # a torch tensor; duck-typed so secd_jax never imports torch
        v = v.detach().cpu().numpy()
    return np.asarray(v)


def from_torch_state_dict(state_dict: Mapping[str, Any], cfg: unet.UNetConfig, *, dtype: Any = None) -> Params:
    """Our params from DP's ConditionalUnet1D state_dict (names and PyTorch shapes; numpy arrays or tensors).

    dtype: None keeps each array's dtype (float64 stays float64 under x64). Raises ValueError naming the
    key on a missing key, an unexpected key or a wrong shape. DP's network has one index embedding, so
    cfg.second_index_embedding must be False (see unet.add_second_index_embedding for a warm start).
    """
    if cfg.second_index_embedding:
        raise ValueError("from_torch_state_dict: DP's state_dict has no second index embedding; load with "
                         "second_index_embedding=False, then call add_second_index_embedding")
    layout = _torch_layout(cfg)
    shapes = unet.param_shapes(cfg)
    missing = [k for k in layout if k not in state_dict]
    extra = [k for k in state_dict if k not in layout]
    if missing:
        raise ValueError(f"from_torch_state_dict: missing key(s) {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                         f"({len(missing)} of {len(layout)}) for config {cfg}")
    if extra:
        raise ValueError(f"from_torch_state_dict: unexpected key(s) {extra[:5]}{' ...' if len(extra) > 5 else ''} "
                         f"for config {cfg}")
    params: Params = {}
    for name, (path, kind) in layout.items():
        a = _to_numpy(state_dict[name])
        want = _to_torch_shape(tuple(unet._get(shapes, path).shape), kind)
        if tuple(a.shape) != want:
            raise ValueError(f"from_torch_state_dict: key {name!r} has shape {tuple(a.shape)}, expected {want} "
                             f"for config {cfg}")
        a = _from_torch(a, kind)
        unet._set(params, path, jnp.asarray(a if dtype is None else a.astype(dtype)))
    return params


def to_torch_state_dict(params: Params, cfg: unet.UNetConfig) -> dict[str, np.ndarray]:
    """Inverse of from_torch_state_dict: DP's names and PyTorch shapes, as numpy arrays."""
    if cfg.second_index_embedding:
        raise ValueError("to_torch_state_dict: DP's network has no second index embedding")
    out = {}
    for name, (path, kind) in _torch_layout(cfg).items():
        a = np.asarray(unet._get(params, path))
        if kind == "linear":
            a = a.T
        elif kind == "conv":
            a = np.transpose(a, (2, 1, 0))
        elif kind == "convT":
            a = np.transpose(a, (1, 2, 0))
        out[name] = np.ascontiguousarray(a)
    return out
