"""Mapping MLP M_e (Sec. 5.4, Eq. 17): Z_e -> (Z_g~, Z_tex~)."""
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

    def forward(self, ze: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.mlp(ze)
        return y[:, :self.z_geo], y[:, self.z_geo:]
