"""PyTorch reference of Diffusion Policy's ConditionalUnet1D, written from Diffusion Policy's
`diffusion_policy/model/diffusion/conditional_unet1d.py` (CNN variant).

Benchmark / test-only (torch is not a runtime dependency of secd_jax). Module and parameter names follow
DP exactly, so `model.load_state_dict` accepts DP checkpoints and the golden file
tests/data/golden/dp_unet_small.npz, and `secd_jax.nn.torch_convert.from_torch_state_dict(model.state_dict(), cfg)`
gives the same network in JAX.

Layout: forward(sample [B, T, Da], timestep [B] or scalar, global_cond [B, G]) -> [B, T, Da], like DP
(which transposes to [B, Da, T] internally for Conv1d).
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        # In x's float dtype (the caller casts the index to the sample's dtype: float32, or float64 for parity).
        dtype = x.dtype if x.is_floating_point() else torch.get_default_dtype()
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=dtype) * -scale)
        emb = x.to(dtype)[:, None] * freqs[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish (names: block.0, block.1)."""

    def __init__(self, inp: int, out: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(inp, out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class Downsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class _Unsqueeze(nn.Module):
    """DP's Rearrange('batch t -> batch t 1'); parameter-free, keeps cond_encoder's indices."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(-1)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int = 3,
                 n_groups: int = 8, cond_predict_scale: bool = False):
        super().__init__()
        self.blocks = nn.ModuleList([
            Conv1dBlock(in_channels, out_channels, kernel_size, n_groups=n_groups),
            Conv1dBlock(out_channels, out_channels, kernel_size, n_groups=n_groups),
        ])
        cond_channels = out_channels * 2 if cond_predict_scale else out_channels
        self.cond_predict_scale = cond_predict_scale
        self.out_channels = out_channels
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cond_channels), _Unsqueeze())
        self.residual_conv = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        embed = self.cond_encoder(cond)
        if self.cond_predict_scale:
            embed = embed.reshape(embed.shape[0], 2, self.out_channels, 1)
            out = embed[:, 0] * out + embed[:, 1]  # no "+1" on the scale
        else:
            out = out + embed
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim: int, global_cond_dim: int | None = None, diffusion_step_embed_dim: int = 256,
                 down_dims: Sequence[int] = (256, 512, 1024), kernel_size: int = 3, n_groups: int = 8,
                 cond_predict_scale: bool = False):
        super().__init__()
        all_dims = [input_dim] + list(down_dims)
        start_dim = down_dims[0]
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed))
        cond_dim = dsed + (global_cond_dim or 0)
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        kw = dict(cond_dim=cond_dim, kernel_size=kernel_size, n_groups=n_groups, cond_predict_scale=cond_predict_scale)
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, **kw),
                                          ConditionalResidualBlock1D(mid, mid, **kw)])
        self.down_modules = nn.ModuleList([])
        for ind, (dim_in, dim_out) in enumerate(in_out):
            is_last = ind >= len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(dim_in, dim_out, **kw),
                ConditionalResidualBlock1D(dim_out, dim_out, **kw),
                Downsample1d(dim_out) if not is_last else nn.Identity()]))
        self.up_modules = nn.ModuleList([])
        for ind, (dim_in, dim_out) in enumerate(reversed(in_out[1:])):
            is_last = ind >= len(in_out) - 1  # never true: every up level upsamples (as in DP)
            self.up_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(dim_out * 2, dim_in, **kw),
                ConditionalResidualBlock1D(dim_in, dim_in, **kw),
                Upsample1d(dim_in) if not is_last else nn.Identity()]))
        # DP passes no n_groups here: the final block always has 8 groups.
        self.final_conv = nn.Sequential(Conv1dBlock(start_dim, start_dim, kernel_size=kernel_size),
                                        nn.Conv1d(start_dim, input_dim, 1))

    def forward(self, sample: torch.Tensor, timestep, global_cond: torch.Tensor | None = None) -> torch.Tensor:
        x = sample.transpose(1, 2)  # [B, T, Da] -> [B, Da, T]
        t = timestep if torch.is_tensor(timestep) else torch.tensor([timestep], device=x.device)
        if t.ndim == 0:
            t = t[None]
        t = t.to(device=x.device, dtype=x.dtype).expand(x.shape[0])
        feat = self.diffusion_step_encoder(t)
        if global_cond is not None:
            feat = torch.cat([feat, global_cond], dim=-1)
        h = []
        for resnet, resnet2, downsample in self.down_modules:
            x = resnet2(resnet(x, feat), feat)
            h.append(x)
            x = downsample(x)
        for m in self.mid_modules:
            x = m(x, feat)
        for resnet, resnet2, upsample in self.up_modules:
            x = torch.cat((x, h.pop()), dim=1)
            x = upsample(resnet2(resnet(x, feat), feat))
        x = self.final_conv(x)
        return x.transpose(1, 2)


def from_config(cfg: Mapping) -> ConditionalUnet1D:
    """Build from a dict of DP constructor arguments (e.g. the golden JSON's 'config')."""
    keys = ("input_dim", "global_cond_dim", "diffusion_step_embed_dim", "down_dims", "kernel_size", "n_groups",
            "cond_predict_scale")
    return ConditionalUnet1D(**{k: (tuple(cfg[k]) if k == "down_dims" else cfg[k]) for k in keys if k in cfg})


def load_npz_state_dict(path: str, prefix: str = "param/") -> dict[str, torch.Tensor]:
    """The golden file's parameters as a state_dict of tensors."""
    d = np.load(path)
    return {k[len(prefix):]: torch.from_numpy(np.array(d[k])) for k in d.files if k.startswith(prefix)}
