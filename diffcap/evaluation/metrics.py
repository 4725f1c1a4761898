"""Image metrics on the masked face and errors of the asset's maps; ``metric(estimate, truth)``.

Images are linear radiance, float (H, W, 3), with a face mask float (H, W) (1 = face). The LDR
form of an image pair is :func:`to_ldr`: both scaled by one exposure taken from the truth (its
masked 99th percentile maps to 1), clipped to [0, 1] and sRGB-encoded.

- PSNR and SSIM: OpenCV contrib's ``quality`` module on the LDR pair at 8-bit range (0..255).
  PSNR over the masked pixels only; SSIM is the masked mean of OpenCV's SSIM map (Gaussian 11x11
  window, sigma 1.5, C1 = (0.01 * 255)^2, C2 = (0.03 * 255)^2) of the pair with the background
  zeroed in both. Both are means over the three channels.
- FLIP: NVIDIA's ``flip-evaluator`` (LDR-FLIP on the LDR pair, HDR-FLIP on the exposure-scaled
  linear pair), mean of its error map over the mask. It ends the process on bad arguments, so
  :func:`flip` checks shapes, finiteness and ranges first and raises InputError.
- LPIPS is not computed: its backbone weights are downloaded at run time, which this machine
  cannot; :data:`LPIPS_SKIPPED` says so in reports.

Map errors (:func:`map_errors`): geometry RMSE over mesh texels and x, y, z in the asset's
normalised units (coordinates in [-1, 1], the paper's Table 2 units) and in millimetres;
mean angle between tangent-space normals (degrees); relative L1 error of albedo and specular,
sum |est - true| / sum |true| over texels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import InputError

LPIPS_SKIPPED = "LPIPS skipped: its backbone weights are not on disk and cannot be downloaded here"


@dataclass(frozen=True)
class ImageMetrics:
    """Masked-face image metrics of one estimate against the truth.

    Fields: psnr (dB, LDR), ssim (LDR, unitless), flip_ldr, flip_hdr (mean FLIP error, 0 = identical)."""

    psnr: float
    ssim: float
    flip_ldr: float
    flip_hdr: float


@dataclass(frozen=True)
class MapErrors:
    """Errors of an asset frame's maps against the truth (see module doc).

    Fields: geo_rmse (normalised units), geo_rmse_mm (mm), normal_deg (degrees), albedo_rel,
    specular_rel (relative L1, unitless); NaN where a map was not compared."""

    geo_rmse: float
    geo_rmse_mm: float
    normal_deg: float = float("nan")
    albedo_rel: float = float("nan")
    specular_rel: float = float("nan")


def _pair(est: np.ndarray, ref: np.ndarray, mask: np.ndarray | None, what: str):
    est, ref = np.asarray(est, np.float32), np.asarray(ref, np.float32)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[2] != 3:
        raise InputError(f"{what}: images must both be (H, W, 3), got {est.shape} and {ref.shape}")
    if not (np.isfinite(est).all() and np.isfinite(ref).all()):
        raise InputError(f"{what}: images hold NaN/Inf")
    m = np.ones(ref.shape[:2], bool) if mask is None else np.asarray(mask) > 0.5
    if m.shape != ref.shape[:2]:
        raise InputError(f"{what}: mask is {m.shape}, images are {ref.shape[:2]}")
    if not m.any():
        raise InputError(f"{what}: the mask is empty")
    return est, ref, m


def exposure_of(ref: np.ndarray, mask: np.ndarray) -> float:
    """The scale that maps the truth's masked 99th percentile (over pixels and channels) to 1."""
    v = float(np.percentile(ref[mask], 99.0))
    return 1.0 / v if v > 0 else 1.0


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def to_ldr(est: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The LDR pair (module doc): exposure from the truth, clip, sRGB; background zeroed."""
    est, ref, m = _pair(est, ref, mask, "to_ldr")
    k = exposure_of(ref, m)
    z = m[..., None]
    return srgb_encode(est * k) * z, srgb_encode(ref * k) * z


def psnr(est_ldr: np.ndarray, ref_ldr: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB) of LDR images in [0, 1] over the masked pixels (OpenCV quality, 8-bit range)."""
    import cv2

    est, ref, m = _pair(est_ldr, ref_ldr, mask, "psnr")
    a = (ref[m] * 255.0).astype(np.float64)[:, None, :]
    b = (est[m] * 255.0).astype(np.float64)[:, None, :]
    vals = cv2.quality.QualityPSNR_compute(a, b, 255.0)[0][:3]
    return float(np.mean([min(v, 100.0) for v in vals]))


def ssim(est_ldr: np.ndarray, ref_ldr: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Masked mean of OpenCV's SSIM map of LDR images in [0, 1] (8-bit range), mean over channels."""
    import cv2

    est, ref, m = _pair(est_ldr, ref_ldr, mask, "ssim")
    z = m[..., None]
    _, smap = cv2.quality.QualitySSIM_compute((ref * z * 255.0).astype(np.float64), (est * z * 255.0).astype(np.float64))
    smap = np.asarray(smap)
    if smap.ndim == 2:
        smap = smap[..., None]
    return float(smap[m].mean())


def flip(est: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None, *, hdr: bool) -> float:
    """Mean FLIP error over the mask. LDR: sRGB-encoded images in [0, 1]; HDR: non-negative
    linear images (exposure-scaled). Inputs are checked here: ``flip-evaluator`` exits the
    process on bad ones."""
    import flip_evaluator

    est, ref, m = _pair(est, ref, mask, "flip")
    if (est < 0).any() or (ref < 0).any():
        raise InputError("flip: images must be non-negative")
    if not hdr and (est.max() > 1 or ref.max() > 1):
        raise InputError("flip: LDR images must lie in [0, 1]")
    if min(ref.shape[:2]) < 2:
        raise InputError(f"flip: images of {ref.shape[1]}x{ref.shape[0]} are too small")
    err, _, _ = flip_evaluator.evaluate(np.ascontiguousarray(ref), np.ascontiguousarray(est), "HDR" if hdr else "LDR",
                                        inputsRGB=not hdr, applyMagma=False, computeMeanError=False)
    return float(np.asarray(err)[..., 0][m].mean())


def flip_map(est: np.ndarray, ref: np.ndarray, *, hdr: bool) -> np.ndarray:
    """FLIP's per-pixel error map float32 (H, W) (same input checks as :func:`flip`)."""
    import flip_evaluator

    est, ref, _ = _pair(est, ref, None, "flip_map")
    if (est < 0).any() or (ref < 0).any() or (not hdr and (est.max() > 1 or ref.max() > 1)):
        raise InputError("flip_map: images out of range")
    err, _, _ = flip_evaluator.evaluate(np.ascontiguousarray(ref), np.ascontiguousarray(est), "HDR" if hdr else "LDR",
                                        inputsRGB=not hdr, applyMagma=False, computeMeanError=False)
    return np.asarray(err, np.float32)[..., 0]


def image_metrics(est: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> ImageMetrics:
    """All image metrics of a linear-radiance estimate against the truth on the mask."""
    est, ref, m = _pair(est, ref, mask, "image_metrics")
    e8, r8 = to_ldr(est, ref, m)
    k = exposure_of(ref, m)
    z = m[..., None]
    return ImageMetrics(psnr(e8, r8, m), ssim(e8, r8, m), flip(e8, r8, m, hdr=False),
                        flip(np.maximum(est, 0) * k * z, ref * k * z, m, hdr=True))


def geometry_rmse(est: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    """RMSE over masked texels and the three coordinates of geometry maps (G, G, 3)."""
    m = np.asarray(mask) > 0.5
    if est.shape != ref.shape or m.shape != ref.shape[:2] or not m.any():
        raise InputError(f"geometry_rmse: shapes {est.shape}, {ref.shape}, mask {m.shape} (or empty mask)")
    d = np.asarray(est, np.float64)[m] - np.asarray(ref, np.float64)[m]
    return float(np.sqrt((d ** 2).mean()))


def normal_angle_deg(est: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean angle (degrees) between normal maps (H, W, 3), each renormalised."""
    a = est / np.maximum(np.linalg.norm(est, axis=-1, keepdims=True), 1e-12)
    b = ref / np.maximum(np.linalg.norm(ref, axis=-1, keepdims=True), 1e-12)
    ang = np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))
    return float(ang.mean() if mask is None else ang[np.asarray(mask) > 0.5].mean())


def relative_l1(est: np.ndarray, ref: np.ndarray) -> float:
    """sum |est - ref| / sum |ref|."""
    den = float(np.abs(ref).sum())
    if den <= 0:
        raise InputError("relative_l1: the reference is all zero")
    return float(np.abs(np.asarray(est, np.float64) - ref).sum() / den)


def map_errors(geo_est, geo_ref, geo_mask, scale_m: float, tex_est=None, tex_ref=None) -> MapErrors:
    """Errors of one frame: geometry maps (G, G, 3) in normalised units (``scale_m`` metres per
    unit, :class:`diffcap.asset.data.GeometryNorm`), optional texture stacks (T, T, 7)
    (albedo 3, normal 3, specular 1) at the same size."""
    g = geometry_rmse(geo_est, geo_ref, geo_mask)
    if tex_est is None:
        return MapErrors(g, g * scale_m * 1000.0)
    if tex_est.shape != tex_ref.shape or tex_ref.shape[-1] != 7:
        raise InputError(f"map_errors: texture stacks {tex_est.shape} vs {tex_ref.shape}")
    return MapErrors(g, g * scale_m * 1000.0, normal_angle_deg(tex_est[..., 3:6], tex_ref[..., 3:6]),
                     relative_l1(tex_est[..., :3], tex_ref[..., :3]), relative_l1(tex_est[..., 6], tex_ref[..., 6]))
