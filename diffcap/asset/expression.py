"""Expression VAE (Sec. 5.1): masked face crop -> (Z_e, Z_v) -> crop.

Images are (B, 3, S, S) float32, linear RGB times the training set's ``image_scale``, background 0.
The decoder carries the constant indicator channel at every convolution input (0 = the
performer; used by cross-identity retargeting later).
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

from .nets import Decoder, Encoder, GaussianHead, NetConfig


class ExpressionVAE(nn.Module):
    """E_e and D_e. The encoder sees the *standardised* crop ``(img - in_mean) / in_scale``:
    buffers set by the trainer from the training crops (their mean crop over frames and views, and
    the RMS of the crops' departure from it); the decoder reconstructs the crop itself. A crop's
    expression changes only a few per cent of its pixels' values: on raw crops the encoder's
    features were dominated by the shared face and lighting, and its Z_e carried too little
    expression for M_e to map (train/README.md). A model built without statistics (zero mean,
    unit scale) encodes the raw crop.

    Args:
        size: crop side S; z_exp, z_view: latent sizes (paper: 256 each); net: layer widths.
    """

    def __init__(self, size: int, z_exp: int, z_view: int, net: NetConfig):
        super().__init__()
        self.enc = Encoder(3, size, net.enc_channels)
        self.head = GaussianHead(self.enc.out_features, {"exp": z_exp, "view": z_view})
        self.dec = Decoder(z_exp + z_view, 3, size, net.dec_channels, indicator=True)
        self.register_buffer("in_mean", torch.zeros(1, 3, size, size))
        self.register_buffer("in_scale", torch.ones(()))

    def _load_from_state_dict(self, state, prefix, *args, **kwargs):
        # checkpoints written before the input statistics existed encode raw crops
        state.setdefault(prefix + "in_mean", torch.zeros_like(self.in_mean))
        state.setdefault(prefix + "in_scale", torch.ones_like(self.in_scale))
        super()._load_from_state_dict(state, prefix, *args, **kwargs)

    def set_input_statistics(self, mean: torch.Tensor, scale: float) -> None:
        """Mean training crop (1, 3, S, S) and the RMS departure from it (the encoder's input units)."""
        self.in_mean.copy_(mean.reshape(self.in_mean.shape))
        self.in_scale.fill_(max(float(scale), 1e-6))

    def encode(self, img: torch.Tensor, dropout: float = 0.0) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """(B, 3, S, S) -> {"exp": (mu, logvar), "view": (mu, logvar)}, each (B, D). ``dropout``:
        rate of dropout on the encoder's features before the head (in train mode only; 0 = none)."""
        h = self.enc((img - self.in_mean) / self.in_scale)
        if dropout > 0:
            h = F.dropout(h, dropout, training=self.training)
        return self.head(h)

    def decode(self, ze: torch.Tensor, zv: torch.Tensor, indicator: torch.Tensor | None = None) -> torch.Tensor:
        """(Z_e (B, De), Z_v (B, Dv), indicator (B,) or None = 0) -> image (B, 3, S, S)."""
        return self.dec(torch.cat([ze, zv], dim=1), indicator)
