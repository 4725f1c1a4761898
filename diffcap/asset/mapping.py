"""Mapping MLP M_e (Sec. 5.4, Eq. 17): Z_e -> (Z_g~, Z_tex~).

The MLP works in standardised units on both ends: its input is (Z_e - ze_mean) / ze_scale and
its output is de-standardised with (z_mean, z_scale), all per-dimension statistics of the
encoded training frames set by the trainer when stage 2 starts (saved with the model). The
expression changes of one performer move the latents by a few percent of their magnitude; in raw
units the MLP learned only their mean within the tiny preset's budget.
"""
from __future__ import annotations

import torch
from torch import nn

from .nets import MLP


class MappingMLP(nn.Module):
    """Z_e (B, De) -> (Z_g (B, Dg), Z_tex (B, Dt)) through ``hidden`` fully connected layers."""

    def __init__(self, z_exp: int, z_geo: int, z_tex: int, hidden: list[int]):
        super().__init__()
        self.z_geo = z_geo
        self.mlp = MLP([z_exp, *hidden, z_geo + z_tex])
        self.register_buffer("ze_mean", torch.zeros(z_exp))
        self.register_buffer("ze_scale", torch.ones(z_exp))
        self.register_buffer("z_mean", torch.zeros(z_geo + z_tex))
        self.register_buffer("z_scale", torch.ones(z_geo + z_tex))

    @torch.no_grad()
    def set_statistics(self, ze: torch.Tensor, zg: torch.Tensor, zt: torch.Tensor) -> None:
        """Per-dimension mean / std of training latents ze (N, De), zg (N, Dg), zt (N, Dt)."""
        z = torch.cat([zg, zt], 1)
        self.ze_mean.copy_(ze.mean(0))
        self.ze_scale.copy_(ze.std(0).clamp_min(1e-4))
        self.z_mean.copy_(z.mean(0))
        self.z_scale.copy_(z.std(0).clamp_min(1e-4))

    def forward(self, ze: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.z_mean + self.z_scale * self.mlp((ze - self.ze_mean) / self.ze_scale)
        return y[:, :self.z_geo], y[:, self.z_geo:]

    def standardised(self, zg: torch.Tensor, zt: torch.Tensor) -> torch.Tensor:
        """(Z_g, Z_tex) -> their concatenation in standardised units (B, Dg + Dt)."""
        return (torch.cat([zg, zt], 1) - self.z_mean) / self.z_scale
