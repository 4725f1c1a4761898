"""Expression VAE (Sec. 5.1): masked face crop -> (Z_e, Z_v) -> crop.

Images are (B, 3, S, S) float32, linear RGB times the training set's ``image_scale``, background 0.
The decoder carries the constant indicator channel at every convolution input (0 = the
performer; used by cross-identity retargeting later).
"""
from __future__ import annotations

import torch
from torch import nn

from .nets import Decoder, Encoder, GaussianHead, NetConfig


class ExpressionVAE(nn.Module):
    """E_e and D_e.

    Args:
        size: crop side S; z_exp, z_view: latent sizes (paper: 256 each); net: layer widths.
    """

    def __init__(self, size: int, z_exp: int, z_view: int, net: NetConfig):
        super().__init__()
        self.enc = Encoder(3, size, net.enc_channels)
        self.head = GaussianHead(self.enc.out_features, {"exp": z_exp, "view": z_view})
        self.dec = Decoder(z_exp + z_view, 3, size, net.dec_channels, indicator=True)

    def encode(self, img: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """(B, 3, S, S) -> {"exp": (mu, logvar), "view": (mu, logvar)}, each (B, D)."""
        return self.head(self.enc(img))

    def decode(self, ze: torch.Tensor, zv: torch.Tensor, indicator: torch.Tensor | None = None) -> torch.Tensor:
        """(Z_e (B, De), Z_v (B, Dv), indicator (B,) or None = 0) -> image (B, 3, S, S)."""
        return self.dec(torch.cat([ze, zv], dim=1), indicator)
