"""Subsurface scattering of skin: the reference renderer's medium and the fast renderer's approximation.

Reference (:func:`medium_dict`, used by diffcap.capture.reference): the skin shape becomes the
boundary of a homogeneous scattering medium (Mitsuba ``homogeneous``, isotropic phase function,
reduced coefficients sigma_s', sigma_a per RGB channel; defaults: Jensen et al. 2001, "skin1",
per mm), rendered by ``volpath``. The boundary is index-matched (``null``): the coat's Fresnel
reflection stays in the specular component (``pplastic`` with zero diffuse), and a smooth
``dielectric`` boundary would block next-event estimation from the LEDs (measured: the
subsurface image of a dielectric-bounded sphere under one polarized LED is all fireflies).

Polarization through the medium, measured (tests/test_capture_subsurface.py): Mitsuba 3.9's
phase functions carry the Stokes vector through every scattering event unchanged, so the
subsurface light of a polarized LED leaves the medium with a degree of linear polarization of
~1.0, where real multiple scattering depolarizes it (Ma et al. 2007; the cross-polarized
separation relies on that). The reference therefore records the subsurface component as
depolarized light: S0 of the Stokes render, of which any analyzer passes one half.

Fast approximation (:func:`screen_space_diffusion`): the fast renderer's diffuse radiance
divided by the albedo (the irradiance term, Fresnel in and out included) is convolved, per
channel, with Burley's normalized diffusion profile R(r) = (e^(-r/d) + e^(-r/3d)) / (8 pi d r)
(Christensen & Burley 2015) in screen space, at the pixel footprint depth / f, within the skin
mask (normalized convolution: no darkening at silhouettes), then multiplied by the albedo again.
d follows the medium: d = l / s, l = 1 / (sigma_s' + sigma_a) the mean free path and
s = 1.85 - A + 7 |A - 0.8|^3 (Burley's fit for the mean free path, searchlight configuration),
A the medium's total diffuse reflectance (:func:`total_reflectance`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SubsurfaceConfig:
    """``[subsurface]`` table of a capture preset."""

    enabled: bool = False
    """fast renderer: blur the skin's diffuse irradiance with the medium's diffusion profile (screen space)"""
    sigma_s_per_mm: tuple[float, float, float] = (0.74, 0.88, 1.01)
    """reduced scattering coefficient sigma_s' (R, G, B), 1/mm (Jensen et al. 2001, skin1)"""
    sigma_a_per_mm: tuple[float, float, float] = (0.032, 0.17, 0.48)
    """absorption coefficient sigma_a (R, G, B), 1/mm (Jensen et al. 2001, skin1)"""
    kernel_radius: float = 4.0
    """fast approximation: kernel half-width in units of the largest channel's 3 d"""

    def __post_init__(self):
        if any(x <= 0 for x in self.sigma_s_per_mm) or any(x < 0 for x in self.sigma_a_per_mm):
            raise ValueError("subsurface.sigma_s_per_mm must be > 0 and sigma_a_per_mm >= 0")
        if len(self.sigma_s_per_mm) != 3 or len(self.sigma_a_per_mm) != 3:
            raise ValueError("subsurface coefficients are RGB triples")

    def single_scattering_albedo(self) -> np.ndarray:
        s, a = np.asarray(self.sigma_s_per_mm, np.float64), np.asarray(self.sigma_a_per_mm, np.float64)
        return s / (s + a)

    def sigma_t_per_m(self) -> np.ndarray:
        return 1000.0 * (np.asarray(self.sigma_s_per_mm, np.float64) + np.asarray(self.sigma_a_per_mm, np.float64))


def total_reflectance(alpha: np.ndarray) -> np.ndarray:
    """Total diffuse reflectance A of an index-matched semi-infinite medium of reduced albedo alpha'
    (classical diffusion with the dipole, Jensen et al. 2001, boundary term A_fresnel = 1)."""
    a = np.asarray(alpha, np.float64)
    s = np.sqrt(3.0 * (1.0 - a))
    return 0.5 * a * (1.0 + np.exp(-(4.0 / 3.0) * s)) * np.exp(-s)


def burley_d(cfg: SubsurfaceConfig) -> np.ndarray:
    """Burley's profile shape parameter d (metres) per channel for the medium of ``cfg``."""
    A = total_reflectance(cfg.single_scattering_albedo())
    s = 1.85 - A + 7.0 * np.abs(A - 0.8) ** 3
    return (1.0 / cfg.sigma_t_per_m()) / s


def burley_profile(r: np.ndarray, d: float) -> np.ndarray:
    """R(r) (1/m^2): normalized diffusion profile, integral over the plane = 1; r, d in metres."""
    r = np.maximum(np.asarray(r, np.float64), 1e-3 * d)
    return (np.exp(-r / d) + np.exp(-r / (3.0 * d))) / (8.0 * math.pi * d * r)


def _kernel(d_px: float, half: int) -> np.ndarray:
    """Pixel-integrated profile (sum 1) on a (2 half + 1)^2 grid, d in pixels (4x4 sub-samples per pixel)."""
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    o = np.arange(-half, half + 1, dtype=np.float64)
    X = (o[:, None] + sub[None, :]).ravel()
    rr = np.hypot(X[:, None], X[None, :])
    k = burley_profile(rr, d_px).reshape(2 * half + 1, 4, 2 * half + 1, 4).sum((1, 3))
    return (k / k.sum()).astype(np.float32)


def screen_space_diffusion(diffuse: np.ndarray, albedo: np.ndarray, skin: np.ndarray, metres_per_pixel: float,
                           cfg: SubsurfaceConfig) -> np.ndarray:
    """The fast approximation: diffuse radiance (H, W, 3) with the skin's irradiance diffused.

    Args:
        diffuse: float32 (H, W, 3) diffuse radiance (albedo x irradiance term).
        albedo: float32 (H, W, 3) the albedo it was rendered with.
        skin: bool (H, W) pixels whose light diffuses (others are returned unchanged).
        metres_per_pixel: pixel footprint on the skin (depth / focal length in pixels).
        cfg: the medium.

    Returns:
        float32 (H, W, 3); energy is kept inside the mask up to the kernel's reach across its border.
    """
    import cv2

    out = np.array(diffuse, np.float32, copy=True)
    if not skin.any():
        return out
    m = skin.astype(np.float32)
    E = np.where(skin[..., None] & (albedo > 1e-4), diffuse / np.maximum(albedo, 1e-4), 0.0).astype(np.float32)
    d_px = burley_d(cfg) / max(metres_per_pixel, 1e-12)
    half = int(min(64, max(1, math.ceil(cfg.kernel_radius * 3.0 * float(d_px.max())))))
    for c in range(3):
        k = _kernel(float(d_px[c]), half)
        num = cv2.filter2D(E[..., c], -1, k, borderType=cv2.BORDER_CONSTANT)
        den = cv2.filter2D(m, -1, k, borderType=cv2.BORDER_CONSTANT)
        blurred = num / np.maximum(den, 1e-6)
        out[..., c] = np.where(skin, albedo[..., c] * blurred, diffuse[..., c])
    return out


def medium_dict(cfg: SubsurfaceConfig, channel: int | None = None) -> dict:
    """Mitsuba ``homogeneous`` medium of ``cfg`` (isotropic phase, reduced coefficients, metres).

    ``channel``: use one channel's coefficients as a scalar (mono variants), else RGB.
    """
    alb = cfg.single_scattering_albedo()
    st = cfg.sigma_t_per_m()
    if channel is not None:
        return {"type": "homogeneous", "albedo": float(alb[channel]), "sigma_t": float(st[channel]), "scale": 1.0,
                "phase": {"type": "isotropic"}}
    return {"type": "homogeneous", "albedo": {"type": "rgb", "value": [float(x) for x in alb]},
            "sigma_t": {"type": "rgb", "value": [float(x) for x in st]}, "scale": 1.0,
            "phase": {"type": "isotropic"}}
