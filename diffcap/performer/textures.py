"""Neutral ground-truth textures in the model's UV atlas: albedo, specular, roughness, normal.

Everything is generated in UV space at the preset's resolution (up to 4096 x 4096), with
float32 arrays and OpenCV filters, seeded per identity:

- albedo rho_d: melanin and blood fraction maps (identity base values, low-frequency
  variation, redder cheeks, nose and lips, darker brows, freckles / pigment spots) through the
  spectral skin model of :mod:`.skin` (linear RGB, D65);
- specular rho_s: ~1 (IOR 1.4 skin), higher on the T-zone (forehead, nose, chin), lower on brows;
- roughness alpha (GGX): lower (oilier) on the T-zone;
- normal: a tangent-space map (OpenGL Y+: x along +u, y along +v) from a height field of pores
  (regional density: nose and cheeks densest) and fine lines.

Region weights come from 3D distances to landmark anchors (:mod:`.regions`) evaluated on a
neutral geometry map at up to 512^2 and resized (they are smooth).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.structures import Mesh, PBRMaps
from .geomap import geometry_map
from .regions import region_weights
from .skin import albedo_from_maps


@dataclass(frozen=True)
class TextureConfig:
    """Neutral texture parameters (``[textures]`` in ``synth/performer_*.toml``)."""

    size: int = 1024
    """Texture resolution H = W (texels), 256 for tests, 4096 at paper size."""
    melanin: float | None = None
    """Epidermal melanin fraction of the identity (None: seeded, log-uniform in melanin_range)."""
    melanin_range: tuple[float, float] = (0.02, 0.3)
    """Range the seeded melanin fraction is drawn from."""
    blood: float | None = None
    """Dermal blood fraction (None: seeded, uniform in 0.015..0.03)."""
    oxygenation: float = 0.75
    """Fraction of oxygenated haemoglobin."""
    freckles: float = 0.5
    """Strength of pigment spots (0 none)."""
    pore_density_mm2: float = 1.2
    """Mean pores per mm^2 (nose and cheeks get up to 2.5x, elsewhere 0.4x)."""
    pore_radius_mm: float = 0.08
    """Gaussian radius of one pore."""
    pore_depth_mm: float = 0.03
    """Depth of one pore."""
    line_depth_mm: float = 0.006
    """Amplitude of the fine-line (micro-wrinkle) noise."""
    specular: float = 1.0
    """Base specular intensity rho_s."""
    roughness: float = 0.38
    """Base GGX alpha."""


@dataclass(frozen=True)
class SkinLayers:
    """The parameter maps behind a set of neutral textures (used again by the dynamic textures).

    Fields:
        melanin: float32 (H, W) melanin fraction.
        blood: float32 (H, W) blood fraction.
        height: float32 (H, W) mesostructure height in mm (pores negative).
        texel_mm: physical size of one texel (mm), from the mesh's 3D/UV area ratio.
        regions: region name -> float32 (H, W) weight in [0, 1].
        mask: bool (H, W) texels covered by the skin charts.
    """

    melanin: np.ndarray
    blood: np.ndarray
    height: np.ndarray
    texel_mm: float
    regions: dict
    mask: np.ndarray


def texel_size_mm(mesh: Mesh, size: int, parts=("face",)) -> float:
    """sqrt(3D area / UV area) of ``parts`` / size, in millimetres per texel."""
    sel = np.unique(np.concatenate([mesh.parts[p] for p in parts if p in mesh.parts]))
    p = mesh.positions[mesh.faces[sel]].astype(np.float64)
    u = mesh.uv[mesh.face_uv[sel]].astype(np.float64)
    a3 = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    e1, e2 = u[:, 1] - u[:, 0], u[:, 2] - u[:, 0]
    a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    return float(np.sqrt(a3 / max(a2, 1e-12)) / size * 1000.0)


def _rng(seed: int, tag: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E47, tag]))


def smooth_noise(shape, sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance Gaussian-filtered white noise float32 (H, W) (generated at a reduced size for
    large sigma, then resized)."""
    H, W = shape
    f = max(1, int(sigma_px // 4))
    h, w = max(4, H // f), max(4, W // f)
    n = rng.standard_normal((h, w)).astype(np.float32)
    s = max(sigma_px / f, 0.5)
    n = cv2.GaussianBlur(n, (0, 0), s, borderType=cv2.BORDER_REFLECT)
    if (h, w) != (H, W):
        n = cv2.resize(n, (W, H), interpolation=cv2.INTER_CUBIC)
    return (n / max(float(n.std()), 1e-12)).astype(np.float32)


def region_maps(mesh: Mesh, landmarks_xyz: np.ndarray, size: int, parts=("skin",)):
    """Region weights resized to (size, size) and the chart mask, from a neutral geometry map."""
    r = min(size, 512)
    g, mask = geometry_map(mesh, r, parts, pad=6, return_mask=True)
    w = region_weights(g, landmarks_xyz)
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((13, 13), np.uint8)) > 0
    out = {}
    for k, v in w.items():
        v = np.where(grown, v, 0).astype(np.float32)
        out[k] = cv2.resize(v, (size, size), interpolation=cv2.INTER_LINEAR) if r != size else v
    m = cv2.resize(mask.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST) > 0 if r != size else mask
    return out, m


def height_to_normal(height_mm: np.ndarray, texel_mm: float) -> np.ndarray:
    """Tangent-space normals float32 (H, W, 3), OpenGL Y+ (x along +u = columns, y along +v =
    up the image), from a height field in mm: n = normalize(-dh/du, -dh/dv, 1)."""
    h = height_mm.astype(np.float32)
    dh_dcol = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT) / (8.0 * texel_mm)
    dh_drow = cv2.Sobel(h, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT) / (8.0 * texel_mm)
    n = np.stack([-dh_dcol, dh_drow, np.ones_like(h)], -1)  # +v is -row, so -dh/dv = +dh/drow
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


def neutral_textures(mesh: Mesh, landmarks_xyz: np.ndarray, cfg: TextureConfig, seed: int) -> tuple[PBRMaps, SkinLayers]:
    """Generate the neutral PBR maps of one identity.

    Args:
        mesh: the identity's neutral mesh (UV atlas of the model, parts incl. ``skin``, ``face``).
        landmarks_xyz: float (68, 3) landmark positions on that mesh (metres).
        cfg: texture parameters (resolution ``cfg.size``).
        seed: identity seed; the same seed gives the same bytes.

    Returns:
        (PBRMaps (size x size), SkinLayers).
    """
    S = int(cfg.size)
    reg, mask = region_maps(mesh, landmarks_xyz, S)
    tmm = texel_size_mm(mesh, S, ("face",) if "face" in mesh.parts else ("skin",))
    r0 = _rng(seed, 0)
    mel = cfg.melanin if cfg.melanin is not None else float(np.exp(r0.uniform(*np.log(cfg.melanin_range))))
    bld = cfg.blood if cfg.blood is not None else float(r0.uniform(0.015, 0.03))
    low = smooth_noise((S, S), 12.0 / tmm, _rng(seed, 1))       # ~1 cm blotches
    mid = smooth_noise((S, S), 2.5 / tmm, _rng(seed, 2))        # ~2.5 mm mottling
    spots = smooth_noise((S, S), max(0.6 / tmm, 0.5), _rng(seed, 3))
    spots = np.clip(spots - 2.0, 0, None) * cfg.freckles         # sparse pigment spots
    melanin = mel * np.exp(0.12 * low + 0.05 * mid) * (1 + 2.5 * reg["brows"]) * (1 - 0.3 * reg["lips"]) * (1 + spots)
    blood = bld * np.exp(0.15 * low + 0.08 * mid) * (1 + 1.0 * reg["cheeks"] + 0.7 * reg["nose"] + 2.5 * reg["lips"])
    albedo = albedo_from_maps(melanin, blood, cfg.oxygenation)

    # mesostructure: pores (regional density) + fine lines
    dens = cfg.pore_density_mm2 * (0.4 + 2.1 * np.maximum(reg["nose"], reg["cheeks"]) + 0.6 * reg["forehead"]
                                   + 0.6 * reg["chin"]) * (1 - reg["lips"]) * (1 - 0.7 * reg["brows"])
    p = np.clip(dens * tmm * tmm, 0, 1)
    imp = (_rng(seed, 4).random((S, S), dtype=np.float32) < p).astype(np.float32)
    sig = max(cfg.pore_radius_mm / tmm, 0.5)
    pores = cv2.GaussianBlur(imp, (0, 0), sig, borderType=cv2.BORDER_REFLECT) * (2 * np.pi * sig * sig)
    pores *= np.clip(1.0 + 0.3 * mid, 0.3, None)
    r5 = _rng(seed, 5)
    lines = np.zeros((S, S), np.float32)
    for ang in (25.0, -35.0, 90.0):
        n = r5.standard_normal((S, S)).astype(np.float32)
        L = max(3, int(round(1.5 / tmm)) | 1)
        k = np.zeros((L, L), np.float32)
        c = L // 2
        cv2.line(k, (int(c - c * np.cos(np.deg2rad(ang))), int(c - c * np.sin(np.deg2rad(ang)))),
                 (int(c + c * np.cos(np.deg2rad(ang))), int(c + c * np.sin(np.deg2rad(ang)))), 1.0, 1)
        k /= np.sqrt((k ** 2).sum())
        lines += cv2.filter2D(n, -1, k, borderType=cv2.BORDER_REFLECT)
    lines /= max(float(lines.std()), 1e-12)
    height = (-cfg.pore_depth_mm * pores + cfg.line_depth_mm * lines * (1 - reg["lips"])).astype(np.float32)
    normal = height_to_normal(height, tmm)

    spec = cfg.specular * (0.75 + 0.45 * reg["tzone"] - 0.35 * reg["brows"] + 0.15 * reg["lips"]) * np.exp(0.08 * low)
    rough = cfg.roughness * (1 - 0.22 * reg["tzone"] - 0.1 * reg["nose"] + 0.15 * reg["brows"]) * np.exp(0.05 * mid)
    maps = PBRMaps(albedo.astype(np.float32), np.clip(spec, 0.2, 2.0).astype(np.float32),
                   np.clip(rough, 0.08, 0.8).astype(np.float32), normal)
    layers = SkinLayers(melanin.astype(np.float32), blood.astype(np.float32), height, tmm, reg, mask)
    return maps, layers
