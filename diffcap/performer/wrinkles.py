"""Dynamic textures from the deformation itself: wrinkles and blood flow per frame.

For every skin triangle the deformation from the neutral to the current (un-posed) surface is
measured in UV space: with J = dp/d(u, v) on each surface, the generalized eigenproblem
``J^T J v = lambda J0^T J0 v`` gives the principal squared stretches lambda and their UV
directions. Compression ``c = 1 - sqrt(lambda_min)`` (0 when not compressed) along ``d`` forms
folds perpendicular to ``d``; stretch ``s = sqrt(lambda_max) - 1`` blanches the skin.

The per-triangle compression tensor ``c d d^T`` is rasterized into UV space (<= 512^2), blurred,
resized to the texture size and eigen-decomposed per texel. Wrinkle height (mm) is
``-depth * g(c) * profile`` with ``g`` a dead zone + saturation ramp and ``profile`` narrow
grooves perpendicular to ``d`` (:func:`fold_pattern`), so the maps are exactly the neutral maps at the neutral frame and grow with the driving
shapes (forehead lines when the brows rise, crow's feet with squint/smile, nasolabial folds,
frown lines between the brows). Blood fraction rises with compression and falls with stretch.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.structures import Mesh, PBRMaps
from .geomap import uv_raster
from .skin import albedo_from_maps
from .textures import SkinLayers, height_to_normal


@dataclass(frozen=True)
class WrinkleConfig:
    """Dynamic-texture parameters (``[wrinkles]`` in ``synth/performer_*.toml``)."""

    depth_mm: float = 0.35
    """Depth of a fully formed wrinkle groove."""
    spacing_mm: float = 3.5
    """Distance between neighbouring wrinkle lines (at least 4 texels are used)."""
    threshold: float = 0.02
    """Compression (1 - stretch) below which no wrinkle forms (the dead zone)."""
    saturation: float = 0.25
    """Compression at which wrinkles reach full depth."""
    blood_compression: float = 1.2
    """Relative blood increase per unit of compression (flushing in folds)."""
    blood_stretch: float = 1.0
    """Relative blood decrease per unit of stretch (blanching)."""
    prone_gain: float = 0.65
    """How much more wrinkle-prone regions (forehead, eyes, nasolabial, glabella) wrinkle: amplitude
    = (1 - prone_gain) + prone_gain * prone weight."""
    raster_cap: int = 512
    """Largest resolution the strain tensor is rasterized at before resizing."""


@dataclass(frozen=True)
class WrinkleFields:
    """Per-frame fields behind the dynamic textures.

    Fields:
        height: float32 (H, W) wrinkle height in mm (<= 0, grooves), added to the neutral height.
        compression: float32 (H, W) compression c in [0, 1).
        blood_delta: float32 (H, W) relative change of the blood fraction.
    """

    height: np.ndarray
    compression: np.ndarray
    blood_delta: np.ndarray


def triangle_strain(neutral: Mesh, mesh: Mesh, faces: np.ndarray):
    """Principal strains of ``faces`` from ``neutral`` to ``mesh`` (same topology and UVs).

    Returns:
        (compression float64 (F,), UV direction of compression float64 (F, 2) unit,
        stretch float64 (F,)); degenerate triangles get zeros.
    """
    f = neutral.faces[faces]
    t = neutral.face_uv[faces]
    uv = neutral.uv.astype(np.float64)
    Du = np.stack([uv[t[:, 1]] - uv[t[:, 0]], uv[t[:, 2]] - uv[t[:, 0]]], -1)  # (F, 2, 2) columns
    det = Du[:, 0, 0] * Du[:, 1, 1] - Du[:, 0, 1] * Du[:, 1, 0]
    ok = np.abs(det) > 1e-14
    det = np.where(ok, det, 1.0)
    inv = np.stack([np.stack([Du[:, 1, 1], -Du[:, 0, 1]], -1), np.stack([-Du[:, 1, 0], Du[:, 0, 0]], -1)], -2) / det[:, None, None]

    def metric(P):
        P = P.astype(np.float64)
        E = np.stack([P[f[:, 1]] - P[f[:, 0]], P[f[:, 2]] - P[f[:, 0]]], -1)  # (F, 3, 2)
        J = E @ inv
        return np.einsum("fki,fkj->fij", J, J)

    G0, G = metric(neutral.positions), metric(mesh.positions)
    # Cholesky of G0 = L L^T (2x2)
    a = np.sqrt(np.maximum(G0[:, 0, 0], 1e-30))
    b = G0[:, 1, 0] / a
    c = np.sqrt(np.maximum(G0[:, 1, 1] - b * b, 1e-30))
    Li = np.zeros_like(G0)
    Li[:, 0, 0] = 1 / a
    Li[:, 1, 0] = -b / (a * c)
    Li[:, 1, 1] = 1 / c
    A = Li @ G @ np.swapaxes(Li, 1, 2)
    tr = A[:, 0, 0] + A[:, 1, 1]
    dif = np.sqrt(np.maximum((A[:, 0, 0] - A[:, 1, 1]) ** 2 + 4 * A[:, 0, 1] ** 2, 0))
    lmin = np.maximum(0.5 * (tr - dif), 0)
    lmax = np.maximum(0.5 * (tr + dif), 0)
    # eigenvector of A for lmin, then v = L^-T w
    w = np.stack([A[:, 0, 1], lmin - A[:, 0, 0]], -1)
    alt = np.stack([lmin - A[:, 1, 1], A[:, 0, 1]], -1)
    use_alt = np.linalg.norm(w, axis=1) < np.linalg.norm(alt, axis=1)
    w = np.where(use_alt[:, None], alt, w)
    small = np.linalg.norm(w, axis=1) < 1e-20
    w[small] = [1.0, 0.0]
    v = np.einsum("fji,fj->fi", Li, w)
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-30)
    comp = np.where(ok, np.clip(1 - np.sqrt(lmin), 0, 1), 0)
    stretch = np.where(ok, np.clip(np.sqrt(lmax) - 1, 0, None), 0)
    return comp, v, stretch


def _ramp(c: np.ndarray, cfg: WrinkleConfig) -> np.ndarray:
    x = np.clip((c - cfg.threshold) / max(cfg.saturation - cfg.threshold, 1e-6), 0, 1)
    return x * x * (3 - 2 * x)  # smoothstep


def strain_maps(neutral: Mesh, mesh: Mesh, size: int, cfg: WrinkleConfig, parts=("skin",)):
    """Texel fields at (size, size): compression c, unit image-space direction (H, W, 2) of
    compression (x = column, y = row), stretch s."""
    r_size = min(size, cfg.raster_cap)
    r, sel = uv_raster(neutral, r_size, parts)
    comp, v, stretch = triangle_strain(neutral, mesh, sel)
    dx, dy = v[:, 0], -v[:, 1]  # UV (u, v) -> image (column, row)
    comps = np.stack([comp * dx * dx, comp * dx * dy, comp * dy * dy, stretch], -1).astype(np.float32)
    tri = r.tri
    img = np.zeros(tri.shape + (4,), np.float32)
    m = tri >= 0
    img[m] = comps[tri[m]]
    wgt = m.astype(np.float32)
    sig = max(r_size / 256.0, 1.0)
    img = cv2.GaussianBlur(img, (0, 0), sig)
    wgt = cv2.GaussianBlur(wgt, (0, 0), sig)
    img = img / np.maximum(wgt, 1e-6)[..., None]
    img[wgt < 1e-3] = 0
    if r_size != size:
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR)
    txx, txy, tyy, st = img[..., 0], img[..., 1], img[..., 2], img[..., 3]
    tr = txx + tyy
    dif = np.sqrt(np.maximum((txx - tyy) ** 2 + 4 * txy ** 2, 0))
    cmax = 0.5 * (tr + dif)
    ex = np.where(np.abs(txy) > 1e-12, txy, np.where(txx >= tyy, 1.0, 0.0))
    ey = np.where(np.abs(txy) > 1e-12, cmax - txx, np.where(txx >= tyy, 0.0, 1.0))
    n = np.maximum(np.hypot(ex, ey), 1e-12)
    return cmax.astype(np.float32), np.stack([ex / n, ey / n], -1).astype(np.float32), st.astype(np.float32)


N_ORIENT = 8


def fold_pattern(direction: np.ndarray, spacing_px: float, where: np.ndarray) -> np.ndarray:
    """Groove profile in [0, 1] (1 = groove floor) of folds perpendicular to ``direction``.

    Straight parallel-line patterns at ``N_ORIENT`` fixed orientations (phase-coherent, with a
    smooth fixed-seed phase wobble so lines are irregular) are blended per texel by how close
    their orientation is to the local compression direction (H, W, 2, image x/y). Blending fixed
    patterns avoids the moire a phase ``x . d(x)`` gives where ``d`` turns.
    """
    import cv2

    H, W = direction.shape[:2]
    sel = np.flatnonzero(where)
    out = np.zeros(H * W, np.float32)
    if sel.size == 0:
        return out.reshape(H, W)
    dflat = direction.reshape(-1, 2)[sel]
    theta = np.arctan2(dflat[:, 1], dflat[:, 0])
    ii = (sel // W).astype(np.float32)
    jj = (sel % W).astype(np.float32)
    rng = np.random.default_rng(0x3A1E)
    sig = 3.0 * spacing_px
    f = max(1, int(sig // 4))
    wob = rng.standard_normal((max(4, H // f), max(4, W // f))).astype(np.float32)
    wob = cv2.GaussianBlur(wob, (0, 0), max(sig / f, 0.5))
    wob *= 1.5 / max(float(wob.std()), 1e-12)  # fixed per size: lines stay put from frame to frame
    wob = cv2.resize(wob, (W, H), interpolation=cv2.INTER_CUBIC).reshape(-1)[sel]
    acc = np.zeros(sel.size, np.float32)
    wsum = np.zeros(sel.size, np.float32)
    for k in range(N_ORIENT):
        tk = np.pi * k / N_ORIENT
        wk = np.clip(np.cos(2 * (theta - tk)), 0, None).astype(np.float32)
        wk *= wk
        wk *= wk
        wk *= wk  # cos^8
        on = wk > 1e-4
        if not on.any():
            continue
        ph = 2 * np.pi * (jj[on] * np.cos(tk) + ii[on] * np.sin(tk)) / spacing_px + wob[on]
        g = (0.5 * (1 + np.cos(ph))).astype(np.float32)
        g *= g
        g *= g  # groove profile ((1 + cos) / 2)^4
        acc[on] += wk[on] * g
        wsum[on] += wk[on]
    out[sel] = np.where(wsum > 0, acc / np.maximum(wsum, 1e-12), 0)
    return out.reshape(H, W)


def wrinkle_fields(neutral: Mesh, mesh: Mesh, layers: SkinLayers, cfg: WrinkleConfig) -> WrinkleFields:
    """Wrinkle height, compression and blood change of ``mesh`` (un-posed) relative to ``neutral``."""
    S = layers.height.shape[0]
    c, d, s = strain_maps(neutral, mesh, S, cfg)
    g = _ramp(c, cfg)
    reg = layers.regions
    prone = np.maximum.reduce([reg[k] for k in ("forehead", "crows_feet", "nasolabial", "glabella", "under_eyes")])
    amp = g * ((1 - cfg.prone_gain) + cfg.prone_gain * prone) * (1 - reg["lips"])
    height = -cfg.depth_mm * amp * fold_pattern(d, max(cfg.spacing_mm / layers.texel_mm, 4.0), amp > 0)
    blood_delta = cfg.blood_compression * np.clip(c - cfg.threshold, 0, None) - cfg.blood_stretch * np.clip(s - cfg.threshold, 0, None)
    blood_delta = np.clip(blood_delta, -0.6, 1.5)
    zero = c <= 0
    blood_delta[zero & (s <= 0)] = 0
    return WrinkleFields(height.astype(np.float32), c, blood_delta.astype(np.float32))


def dynamic_maps(neutral_maps: PBRMaps, layers: SkinLayers, fields: WrinkleFields, oxygenation: float = 0.75) -> PBRMaps:
    """The frame's PBR maps: neutral maps with wrinkle normals and blood-flow albedo.

    Texels where the fields are zero keep the neutral values bit for bit.
    """
    moved_h = fields.height != 0
    moved_b = fields.blood_delta != 0
    albedo = neutral_maps.albedo
    if moved_b.any():
        albedo = albedo.copy()
        alb = albedo_from_maps(layers.melanin, layers.blood * (1 + fields.blood_delta), oxygenation)
        albedo[moved_b] = alb[moved_b]
    normal = neutral_maps.normal
    spec = neutral_maps.specular
    if moved_h.any():
        # normals change within the Sobel footprint of a changed height texel
        near = cv2.dilate(moved_h.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        nn = height_to_normal(layers.height + fields.height, layers.texel_mm)
        normal = normal.copy()
        normal[near] = nn[near]
        groove = np.clip(-fields.height / 0.35, 0, 1)
        spec = spec.copy()
        spec[moved_h] = (spec * (1 - 0.25 * groove))[moved_h]
    return PBRMaps(albedo, spec, neutral_maps.roughness, normal)


def wrinkle_energy(fields: WrinkleFields, region: np.ndarray | None = None) -> float:
    """Mean squared wrinkle height (mm^2) over a region weight map (H, W) (None: everywhere)."""
    h2 = fields.height.astype(np.float64) ** 2
    if region is None:
        return float(h2.mean())
    w = region.astype(np.float64)
    return float((h2 * w).sum() / max(w.sum(), 1e-12))
