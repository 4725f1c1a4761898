"""The whole asset: expression, geometry and texture VAEs plus M_e, built from one ModelConfig.

A checkpoint stores ``ModelConfig`` as a dict ("model args"); :func:`build_model` rebuilds the
exact architecture from it, and :meth:`FacialAsset.infer` is Eq. 19.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from .expression import ExpressionVAE
from .geometry import GeometryVAE
from .mapping import MappingMLP
from .nets import NetConfig
from .texture import TextureVAE


def _net(enc, dec):
    return field(default_factory=lambda: NetConfig(list(enc), list(dec)))


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the asset (the paper preset uses the paper's numbers)."""

    image_size: int = 256
    """Face crop side S the expression VAE sees (crops are resampled from the set's 256)."""
    geometry_size: int = 256
    """Geometry map side G."""
    texture_size: int = 512
    """Texture stack side T."""
    z_exp: int = 256
    """Expression latent size (paper: 256)."""
    z_view: int = 256
    """Viewpoint latent size (paper: 256)."""
    z_geo: int = 256
    """Geometry latent size."""
    z_pose: int = 256
    """Pose latent size (paper: 256)."""
    z_tex: int = 256
    """Texture latent size."""
    expression: NetConfig = _net([32, 64, 128, 256, 256, 256], [256, 128, 64, 32, 16])
    """Expression encoder/decoder widths (6 stride-2 convs; 5 upsampling stages)."""
    geometry: NetConfig = _net([32, 64, 128, 256, 256, 256], [256, 128, 64, 32, 16])
    """Geometry encoder/decoder widths."""
    texture: NetConfig = _net([32, 64, 128, 256, 256, 256], [256, 128, 64, 32, 16])
    """Texture encoder/decoder widths."""
    pose_hidden: int = 128
    """Width of the pose MLP M_p."""
    map_hidden: list[int] = field(default_factory=lambda: [512, 512])
    """Hidden widths of the mapping MLP M_e."""
    wrinkle_maps: bool = field(default=True, metadata={"absent": True})  # before it existed: wrinkle maps
    """Texture VAE decodes wrinkle maps over the neutral (Eq. 14); False: the Sec. 7.3 ablation, direct
    texture prediction upsampled at inference (:class:`~diffcap.asset.texture.TextureVAE`)."""


class FacialAsset(nn.Module):
    """Container of the four networks. ``neutral`` is the (7, T, T) neutral stack."""

    def __init__(self, cfg: ModelConfig, neutral: torch.Tensor | None = None):
        super().__init__()
        self.cfg = cfg
        self.expr = ExpressionVAE(cfg.image_size, cfg.z_exp, cfg.z_view, cfg.expression)
        self.geom = GeometryVAE(cfg.geometry_size, cfg.z_geo, cfg.z_pose, cfg.geometry, cfg.pose_hidden)
        self.tex = TextureVAE(cfg.texture_size, cfg.z_tex, cfg.texture, neutral, cfg.wrinkle_maps)
        self.map = MappingMLP(cfg.z_exp, cfg.z_geo, cfg.z_tex, list(cfg.map_hidden))

    @torch.no_grad()
    def infer(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Eq. 19: image (B, 3, S, S) -> (geometry map (B, 3, G, G) normalised head frame,
        wrinkle maps W (B, 7, T, T), texture stack W + N (B, 7, T, T)); view and pose latents ignored."""
        ze = self.expr.encode(img)["exp"][0]
        zg, zt = self.map(ze)
        w = self.tex.wrinkles(zt)
        return self.geom.decode(zg), w, w + self.tex.neutral


def model_args(cfg: ModelConfig) -> dict:
    """ModelConfig -> plain dict stored in checkpoints."""
    return asdict(cfg)


def build_model(args: dict, neutral: torch.Tensor | None = None) -> FacialAsset:
    """Rebuild the architecture from checkpoint ``model_args``."""
    from ..core.config import from_dict

    return FacialAsset(from_dict(ModelConfig, args, "model"), neutral)


def evaluated_state(ck: dict, model: nn.Module) -> dict:
    """The weights of a training checkpoint that validation evaluated: with weight averaging on
    (an ``ema`` entry) the average's parameters with the live buffers, else ``ck["model"]``.
    ``best.pt`` holds the average as its ``model`` already; ``last.pt`` holds both."""
    if ck.get("ema") is None:
        return ck["model"]
    params = {k for k, _ in model.named_parameters()}
    return {k: ck["ema"]["module." + k] if k in params else v for k, v in ck["model"].items()}
