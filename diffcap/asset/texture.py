"""Texture VAE (Sec. 5.3): 7-channel texture stack -> Z_tex -> wrinkle maps W; T = W + N (Eq. 14).

Stacks are (B, 7, T, T) float32: albedo (linear RGB) 3, tangent-space normal 3, specular 1
(``diffcap.dataset.layout.TEXTURE_CHANNELS``). At inference W is upsampled bilinearly and added
to the full-resolution neutral textures (:func:`compose_full`).

``wrinkle_maps=False`` is the ablation of Sec. 7.3 ("without wrinkle maps"): the VAE's base is the
neutral's per-channel mean (a flat stack, no spatial detail), so the decoder predicts the whole
texture directly, and at inference that stack is upsampled as a whole (:meth:`TextureVAE.full`):
no full-resolution neutral detail is added.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .nets import Decoder, Encoder, GaussianHead, NetConfig

N_CHANNELS = 7


class TextureVAE(nn.Module):
    """E_tex and D_tex with the neutral stack as a buffer. The encoder sees the standardised
    difference to the neutral, (T - N) / wrinkle_scale (RMS over the training frames, set by the
    trainer), and the decoder's output is scaled back by it (the paper encodes T itself).

    Args:
        size: stack side T; z_tex: latent size; net: layer widths;
        neutral: float32 (7, T, T) neutral stack at training resolution (saved with the model);
        wrinkle_maps: False: the base is the neutral's per-channel mean (direct texture prediction).
    """

    def __init__(self, size: int, z_tex: int, net: NetConfig, neutral: torch.Tensor | None = None,
                 wrinkle_maps: bool = True):
        super().__init__()
        self.wrinkle_maps = wrinkle_maps
        if neutral is not None and not wrinkle_maps:
            neutral = neutral.mean(dim=(-2, -1), keepdim=True).expand_as(neutral).contiguous()
        self.enc = Encoder(N_CHANNELS, size, net.enc_channels)
        self.head = GaussianHead(self.enc.out_features, {"tex": z_tex})
        self.dec = Decoder(z_tex, N_CHANNELS, size, net.dec_channels, zero_init=True)
        self.register_buffer("neutral", neutral if neutral is not None else torch.zeros(N_CHANNELS, size, size))
        self.register_buffer("wrinkle_scale", torch.ones(()))

    def encode(self, tex: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """(B, 7, T, T) -> {"tex": (mu, logvar)}; the encoder sees (T - N) / wrinkle_scale."""
        return self.head(self.enc((tex - self.neutral) / self.wrinkle_scale))

    def wrinkles(self, z: torch.Tensor) -> torch.Tensor:
        """Z_tex (B, D) -> wrinkle maps W (B, 7, T, T)."""
        return self.wrinkle_scale * self.dec(z)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Z_tex -> reconstructed stack W + N (B, 7, T, T)."""
        return self.wrinkles(z) + self.neutral

    def full(self, w: torch.Tensor, neutral_full: torch.Tensor) -> torch.Tensor:
        """Wrinkle maps W (B, 7, T, T) -> full-resolution stack (B, 7, H, W) at ``neutral_full``'s
        (7, H, W) size: W upsampled + the full neutral (:func:`compose_full`), or without wrinkle
        maps the decoded stack W + base upsampled as a whole (:func:`upsample_stack`)."""
        if self.wrinkle_maps:
            return compose_full(w, neutral_full)
        return upsample_stack(w + self.neutral, neutral_full.shape[-2:])


def upsample_stack(T: torch.Tensor, size) -> torch.Tensor:
    """A stack (B, 7, T, T) upsampled bilinearly to ``size`` (H, W); normals renormalised."""
    up = F.interpolate(T, size=tuple(size), mode="bilinear", align_corners=False)
    return torch.cat([up[:, :3], F.normalize(up[:, 3:6], dim=1, eps=1e-8), up[:, 6:]], dim=1)


def compose_full(w: torch.Tensor, neutral_full: torch.Tensor) -> torch.Tensor:
    """Wrinkle maps (B, 7, T, T) upsampled to the neutral's size and added: (B, 7, H, W).

    ``neutral_full`` is (7, H, W). Normals are renormalised to unit length.
    """
    h, wd = neutral_full.shape[-2:]
    up = F.interpolate(w, size=(h, wd), mode="bilinear", align_corners=False)
    out = up + neutral_full
    n = F.normalize(out[:, 3:6], dim=1, eps=1e-8)
    return torch.cat([out[:, :3], n, out[:, 6:]], dim=1)
