"""A trained asset as the applications use it: crops -> Z_e -> geometry, wrinkle maps, meshes.

:class:`Asset` wraps a checkpoint (``diffcap train``'s ``best.pt`` / ``last.pt``) with its
normalisation, template mesh and full-resolution neutral textures. Every function is Eq. 19 split
at Z_e so that retargeting and editing can reuse the halves. Shapes: crops float32 (F, S, S, 3)
linear RGB (not yet times ``image_scale``); geometry maps float32 (F, G, G, 3) head-frame metres;
wrinkle maps float32 (F, 7, T, T) at model resolution; vertices float32 (F, N, 3) metres.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..asset.data import GeometryNorm
from ..asset.infer import _sample_vertices_np, load_checkpoint
from ..asset.model import FacialAsset
from ..core.errors import InputError
from ..core.structures import Mesh

REQUIRED_KEYS = ("norm", "image_scale", "template", "neutral_full")


def training_set_of(checkpoint: Path) -> Path | None:
    """The training set the checkpoint's run folder manifest names, or None."""
    import json

    try:
        return Path(json.loads((Path(checkpoint).parent / "manifest.json").read_text())["data"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _neutral_roughness(ck: dict, checkpoint: Path) -> tuple[np.ndarray | None, str]:
    if "neutral_roughness" in ck:
        return np.ascontiguousarray(ck["neutral_roughness"].float().numpy()), "checkpoint"
    data = training_set_of(checkpoint)
    if data is None or not (data / "index.json").is_file():
        return None, "none"
    from ..dataset.layout import TrainingSet

    try:
        return np.ascontiguousarray(TrainingSet.open(data, check_files=False).neutral_maps().roughness, np.float32), \
            f"training set {data}"
    except (OSError, ValueError, KeyError, InputError):
        return None, "none"


@dataclass
class Asset:
    """A loaded asset checkpoint (see module doc)."""

    model: FacialAsset
    ck: dict
    norm: GeometryNorm
    template: Mesh
    box: tuple[float, float, float, float]
    neutral_full: torch.Tensor
    """float32 (7, H, W) full-resolution neutral stack."""
    path: Path
    neutral_roughness: np.ndarray | None = None
    """float32 (H, W) GGX alpha: the training set's neutral roughness map (the asset decodes no
    roughness: its texture stack is albedo, normal, specular), or None when neither the checkpoint
    nor the training set its run folder names has one (checkpoints of older code)."""
    roughness_source: str = "none"
    """Where :attr:`neutral_roughness` came from: ``checkpoint``, ``training set PATH`` or ``none``."""

    @staticmethod
    def load(path: str | Path, device: str = "cpu") -> "Asset":
        model, ck = load_checkpoint(path, device)
        missing = [k for k in REQUIRED_KEYS if k not in ck]
        if missing:
            raise InputError(f"{path}: not an asset training checkpoint (missing {', '.join(missing)})")
        tm = ck["template"]
        mesh = Mesh(np.asarray(tm["positions"], np.float32), np.asarray(tm["faces"]), np.asarray(tm["uv"], np.float32),
                    np.asarray(tm["face_uv"]))
        norm = GeometryNorm(tuple(ck["norm"]["centre"]), float(ck["norm"]["scale"]))
        nf = ck["neutral_full"].float().to(device)
        rough, src = _neutral_roughness(ck, Path(path))
        if rough is not None and rough.shape != tuple(nf.shape[-2:]):
            rough = F.interpolate(torch.from_numpy(rough)[None, None], size=nf.shape[-2:], mode="bilinear",
                                  align_corners=False)[0, 0].numpy()
        return Asset(model, ck, norm, mesh, tuple(ck.get("geometry_uv_box", (0.0, 0.0, 1.0, 1.0))), nf, Path(path),
                     rough, src)

    def roughness(self, fallback: float) -> np.ndarray:
        """The neutral roughness map at the full texture size, or ``fallback`` everywhere when the
        asset has none (:attr:`roughness_source` ``none``)."""
        if self.neutral_roughness is not None:
            return self.neutral_roughness
        return np.full(tuple(self.neutral_full.shape[-2:]), fallback, np.float32)

    @property
    def device(self):
        return self.neutral_full.device

    @property
    def geometry_mask(self) -> np.ndarray:
        g = self.model.cfg.geometry_size
        m = self.ck.get("geometry_mask")
        return np.ones((g, g), np.float32) if m is None else np.asarray(m, np.float32)

    def images(self, crops: np.ndarray) -> torch.Tensor:
        """Crops (F, s, s, 3) linear RGB -> model input (F, 3, S, S) times ``image_scale``."""
        x = torch.from_numpy(np.ascontiguousarray(crops, np.float32)).permute(0, 3, 1, 2)
        S = self.model.cfg.image_size
        if x.shape[-1] != S:
            x = F.interpolate(x, size=(S, S), mode="area" if x.shape[-1] > S else "bilinear")
        return (x * float(self.ck["image_scale"])).to(self.device)

    @torch.no_grad()
    def encode(self, images: torch.Tensor, batch: int = 64) -> torch.Tensor:
        """(F, 3, S, S) model input -> Z_e means (F, De)."""
        return torch.cat([self.model.expr.encode(images[k:k + batch])["exp"][0] for k in range(0, len(images), batch)])

    @torch.no_grad()
    def decode(self, ze: torch.Tensor) -> tuple[np.ndarray, torch.Tensor]:
        """Z_e (F, De) -> (geometry maps (F, G, G, 3) metres, masked; wrinkle maps W (F, 7, T, T))."""
        zg, zt = self.model.map(ze)
        G = self.model.geom.decode(zg)
        W = self.model.tex.wrinkles(zt)
        Gm = self.norm.inverse(G.permute(0, 2, 3, 1).cpu().numpy()).astype(np.float32)
        return Gm * self.geometry_mask[None, ..., None], W

    def vertices(self, gmaps: np.ndarray) -> np.ndarray:
        """Geometry maps (F, G, G, 3) -> template vertices (F, N, 3) (outside the UV box: the template's)."""
        return np.stack([_sample_vertices_np(g, self.template, self.box) for g in gmaps]).astype(np.float32)

    def full_textures(self, W: torch.Tensor, neutral_full: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One frame's W (7, T, T) -> (stack W + N (H, W, 7), upsampled W (H, W, 7)) at the neutral's size."""
        nf = self.neutral_full if neutral_full is None else neutral_full
        full = self.model.tex.full(W[None], nf)[0]  # W + neutral (or the no-wrinkle-map ablation's stack)
        up = F.interpolate(W[None], size=nf.shape[-2:], mode="bilinear", align_corners=False)[0]
        return full.permute(1, 2, 0).cpu().numpy(), up.permute(1, 2, 0).cpu().numpy()

    def map_vertices(self) -> np.ndarray:
        """Ids of the template vertices the geometry map drives and its mask covers: UV inside the
        map's box and a bilinear mask sample of 1 (to 1e-6: the texels around the vertex that weigh
        in are all valid). The
        others keep the template's position (:meth:`vertices`) or sample masked-out texels."""
        from ..asset.render_loss import sample_vertices, uv_to_grid

        tm = self.template
        uv = np.zeros((tm.n_vertices, 2), np.float32)
        uv[tm.faces.ravel()] = tm.uv[tm.face_uv.ravel()]  # one UV per vertex, as vertices() samples
        u0, v0, u1, v1 = self.box
        inside = (uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1)
        m = torch.from_numpy(np.repeat(self.geometry_mask[None], 3, 0))
        on = sample_vertices(m, uv_to_grid(uv, self.box)).numpy()[:, 0] > 1.0 - 1e-6
        return np.nonzero(inside & on)[0]

    @torch.no_grad()
    def rigid_vertices(self, fraction: float = 0.2, samples: int = 64, seed: int = 0) -> np.ndarray:
        """Vertex ids (driven by the geometry map) that move least when Z_e is drawn from the
        training distribution (per-dimension mean / std of the mapping's statistics): the asset's
        own rigid region, independent of any footage."""
        g = torch.Generator().manual_seed(seed)
        m = self.model.map
        ze = m.ze_mean + m.ze_scale * torch.randn(samples, m.ze_mean.numel(), generator=g).to(self.device)
        V = self.vertices(self.decode(ze)[0])
        std = np.linalg.norm(V.std(0), axis=1)
        driven = np.nonzero(std > 0)[0]
        k = max(1, int(round(fraction * len(driven))))
        return driven[np.argsort(std[driven])[:k]]
