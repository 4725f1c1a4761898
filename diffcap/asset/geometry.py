"""Geometry VAE (Sec. 5.2): geometry map -> (Z_g, Z_p); D_g(Z_g, Z_p) = M_p(Z_p) (x) D_g'(Z_g).

The pose MLP M_p outputs a 6D rotation (two columns, Gram-Schmidt, Zhou et al. 2019) and a
translation, so the pose latent can only move the decoded face rigidly (Eq. 11). Geometry maps
are (B, 3, G, G) float32 in *normalised* head-frame coordinates (about [-1, 1], see
``data.GeometryNorm``); texels off the mesh are 0 and masked out of every loss.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .nets import MLP, Decoder, Encoder, GaussianHead, NetConfig


def rotation_from_6d(x: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> rotation matrices (B, 3, 3) whose first two columns are Gram-Schmidt of x's halves."""
    a, b = x[:, :3], x[:, 3:]
    c1 = nn.functional.normalize(a, dim=1, eps=1e-8)
    b = b - (c1 * b).sum(1, keepdim=True) * c1
    c2 = nn.functional.normalize(b, dim=1, eps=1e-8)
    c3 = torch.cross(c1, c2, dim=1)
    return torch.stack([c1, c2, c3], dim=2)


def apply_rigid(g: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Rigidly move a geometry map: (B, 3, H, W), R (B, 3, 3), t (B, 3) -> R @ g + t per texel."""
    return torch.einsum("bij,bjhw->bihw", R, g) + t[:, :, None, None]


class PoseMLP(nn.Module):
    """M_p: Z_p (B, D) -> (R (B, 3, 3), t (B, 3)); Z_p = 0 decodes to the identity at initialisation."""

    def __init__(self, z_pose: int, hidden: int):
        super().__init__()
        self.mlp = MLP([z_pose, hidden, hidden, 9])
        last = self.mlp.net[-1]
        with torch.no_grad():
            last.weight.mul_(0.01)
            last.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0]))

    def forward(self, zp):
        y = self.mlp(zp)
        return rotation_from_6d(y[:, :6]), y[:, 6:]


class GeometryVAE(nn.Module):
    """E_g, D_g' and M_p. D_g' predicts an offset from the buffer ``template`` (the mean training
    geometry map, set by the trainer) in units of ``offset_scale`` (RMS of the training maps'
    offsets), like the texture branch predicts wrinkles on the neutral; the encoder sees the
    standardised offset. (Expression changes are ~1% of the head's extent: without this the
    encoder drowned them in the common shape and decoded the mean.)

    Args:
        size: geometry map side G; z_geo, z_pose: latent sizes; net: layer widths; pose_hidden: M_p width.
    """

    def __init__(self, size: int, z_geo: int, z_pose: int, net: NetConfig, pose_hidden: int = 128):
        super().__init__()
        self.enc = Encoder(3, size, net.enc_channels)
        self.head = GaussianHead(self.enc.out_features, {"geo": z_geo, "pose": z_pose})
        self.dec = Decoder(z_geo, 3, size, net.dec_channels, zero_init=True)
        self.pose = PoseMLP(z_pose, pose_hidden)
        self.z_pose = z_pose
        self.register_buffer("canonical_pose", torch.zeros(z_pose))
        self.register_buffer("template", torch.zeros(1, 3, size, size))
        self.register_buffer("offset_scale", torch.ones(()))

    def encode(self, g: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """(B, 3, G, G) -> {"geo": (mu, logvar), "pose": (mu, logvar)}. The encoder sees the
        standardised offset (g - template) / offset_scale."""
        return self.head(self.enc((g - self.template) / self.offset_scale))

    def decode(self, zg: torch.Tensor, zp: torch.Tensor | None = None) -> torch.Tensor:
        """(Z_g (B, Dg), Z_p (B, Dp)) -> geometry map (B, 3, G, G). ``zp=None`` uses the buffer
        ``canonical_pose``: the mean pose latent of the un-augmented training maps (head frame),
        set by the trainer at evaluations of stages 1-2 and fixed from the start of stage 3, whose
        end-to-end term trains this inference path; inference ignores the image's pose (Eq. 19)."""
        if zp is None:
            zp = self.canonical_pose.expand(zg.shape[0], self.z_pose)
        R, t = self.pose(zp)
        return apply_rigid(self.template + self.offset_scale * self.dec(zg), R, t)


def random_rigid(n: int, max_deg: float, max_trans: float, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Random rotations (axis uniform, angle uniform in [0, max_deg]) and translations
    (uniform in [-max_trans, max_trans]^3), drawn from ``gen``: (R (n, 3, 3), t (n, 3))."""
    axis = nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=1)
    ang = torch.rand(n, generator=gen) * math.radians(max_deg)
    K = torch.zeros(n, 3, 3)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(1, 2)
    s, c = torch.sin(ang)[:, None, None], torch.cos(ang)[:, None, None]
    R = torch.eye(3).expand(n, 3, 3) + s * K + (1 - c) * (K @ K)
    t = (torch.rand(n, 3, generator=gen) * 2 - 1) * max_trans
    return R, t


def augment(g: torch.Tensor, mask: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Apply a rigid augmentation to masked geometry maps; off-mesh texels stay 0."""
    return apply_rigid(g, R, t) * mask
