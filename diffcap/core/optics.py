"""The optics every stage shares, written once in numpy: Fresnel, GGX, Smith, the analyzer.

This is the reference form. The fast renderer's Dr.Jit kernel (diffcap.capture.fast) uses
Mitsuba's own forms (``mi.fresnel_polarized``, ``mi.MicrofacetDistribution``), the fused
recovery kernels (diffcap.recover.photometric.fused) a Dr.Jit transcription of this module;
tests/test_core_optics.py checks both against these functions.

Conventions (docs/NOTATION.md): light in air (index 1) meets a dielectric of relative index
``eta`` > 1; ``cos_i`` is the cosine between the incident direction and the normal (clipped to
[0, 1]); vectors are (..., 3) in one frame (world, unless a docstring says otherwise).
Amplitude signs follow Mitsuba's ``fresnel_polarized``: r_p > 0 from normal incidence to Brewster's angle, < 0 beyond.
"""
from __future__ import annotations

import math

import numpy as np


def normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Unit vectors along the last axis (zero vectors stay zero)."""
    v = np.asarray(v)
    if v.ndim < 2 or v.shape[-1] != 3 or v.dtype.kind != "f":
        n = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
        return v / np.maximum(n, eps)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]  # the same sum, x^2 + y^2 + z^2 in order, without einsum's overhead
    s = x * x
    s += y * y
    s += z * z
    np.sqrt(s, out=s)
    np.maximum(s, eps, out=s)
    return v / s[..., None]


# ---------------------------------------------------------------------------- Fresnel
def fresnel_amplitudes(cos_i: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """(r_s, r_p) reflected amplitudes of the s and p waves (Mitsuba's ``fresnel_polarized``, real part)."""
    c = np.clip(cos_i, 0.0, 1.0)
    ct = np.sqrt(np.maximum(1.0 - (1.0 - c * c) / (eta * eta), 0.0))
    rs = (c - eta * ct) / np.maximum(c + eta * ct, 1e-12)
    rp = (eta * c - ct) / np.maximum(eta * c + ct, 1e-12)
    return rs, rp


def fresnel_sp(cos_i: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """(R_s, R_p) Fresnel reflectances (intensities) of the s and p waves."""
    rs, rp = fresnel_amplitudes(cos_i, eta)
    return rs * rs, rp * rp


def fresnel_dielectric(cos_i: np.ndarray, eta: float) -> np.ndarray:
    """Unpolarized Fresnel reflectance 0.5 (R_s + R_p) (Mitsuba's ``fresnel``)."""
    Rs, Rp = fresnel_sp(cos_i, eta)
    return 0.5 * (Rs + Rp)


def plane_fraction(e: np.ndarray, s: np.ndarray, min_s2: float = 1e-12) -> np.ndarray:
    """q = (e.s)^2 / (|e|^2 |s|^2): the share of a linear polarization e along s (0.5 where |s|^2 <= min_s2).

    With s = n x l the normal of the plane of incidence, q is the s-wave fraction of the field e.
    """
    s2 = np.einsum("...i,...i->...", s, s)
    e2 = np.einsum("...i,...i->...", e, e)
    q = np.einsum("...i,...i->...", e, s) ** 2 / np.maximum(e2 * s2, 1e-12)
    return np.where(s2 > min_s2, q, 0.5)


def polarized_transmission(cos_i: np.ndarray, q: np.ndarray, eta: float) -> np.ndarray:
    """Fresnel transmission T_p + (T_s - T_p) q = (1 - R_p) + (R_p - R_s) q of light with s-fraction q."""
    Rs, Rp = fresnel_sp(cos_i, eta)
    return (1.0 - Rp) + (Rp - Rs) * q


def exit_transmission(n: np.ndarray, v: np.ndarray, ior: float, analyzer: np.ndarray | None) -> np.ndarray:
    """float32 (M,): Fresnel transmission of depolarized light out of the surface toward v, through the analyzer.

    Unpolarized (analyzer None): 1 - F. With an analyzer of axis a (M, 3): T_p + (T_s - T_p) q,
    q = (a.s)^2 / |s|^2, s = n x v. Relative to the analyzer's transmission of depolarized light.
    """
    cos = np.einsum("mi,mi->m", n, v)
    Rs, Rp = fresnel_sp(cos, ior)
    if analyzer is None:
        return (1.0 - 0.5 * (Rs + Rp)).astype(np.float32)
    so = np.cross(n, v)
    s2 = np.einsum("mi,mi->m", so, so)
    q = np.where(s2 > 1e-12, np.einsum("mi,mi->m", so, analyzer) ** 2 / np.maximum(s2, 1e-12), 0.5)
    return ((1.0 - Rp) + (Rp - Rs) * q).astype(np.float32)


# ---------------------------------------------------------------------------- GGX microfacets
def ggx_d(cos_h: np.ndarray, alpha: float) -> np.ndarray:
    """GGX normal distribution D(h) of cos(theta_h) (isotropic ``alpha``; 0 for back-facing h)."""
    c2 = cos_h * cos_h
    a2 = alpha * alpha
    den = c2 * (a2 - 1.0) + 1.0
    return np.where(cos_h > 0, a2 / (math.pi * den * den), 0.0)


def smith_g1(cos_w: np.ndarray, alpha: float, w_dot_h: np.ndarray | None = None) -> np.ndarray:
    """Smith masking G1(w) of GGX; with ``w_dot_h`` it is 0 where w and h lie on opposite sides (Mitsuba's check)."""
    c2 = np.clip(cos_w * cos_w, 1e-12, 1.0)
    tan2 = (1.0 - c2) / c2
    g = 2.0 / (1.0 + np.sqrt(1.0 + alpha * alpha * tan2))
    return g if w_dot_h is None else np.where(w_dot_h * cos_w > 0, g, 0.0)


def specular_brdf_cos(n: np.ndarray, wi: np.ndarray, wo: np.ndarray, alpha: float, ior: float) -> np.ndarray:
    """f_s cos(theta_i) of a GGX dielectric lobe, unpolarized: F D G / (4 cos_o), unit vectors (..., 3).

    Mitsuba's ``roughplastic`` specular term (``nonlinear`` off, no diffuse).
    """
    h = wi + wo
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
    ci = np.einsum("...i,...i->...", n, wi)
    co = np.einsum("...i,...i->...", n, wo)
    ch = np.einsum("...i,...i->...", n, h)
    F = fresnel_dielectric(np.einsum("...i,...i->...", wi, h), ior)
    val = F * ggx_d(ch, alpha) * smith_g1(ci, alpha) * smith_g1(co, alpha) / (4.0 * np.maximum(co, 1e-6))
    return np.where((ci > 0) & (co > 0), val, 0.0)


# ---------------------------------------------------------------------------- the analyzer
def analyzer_axes(d: np.ndarray, up: np.ndarray, theta_deg: float) -> np.ndarray:
    """float32 (M, 3) world transmission axes of an analyzer at ``theta_deg`` for ray directions d (M, 3).

    The Stokes frame of Mitsuba's ``stokes`` integrator (docs/NOTATION.md): x = d x up (image +x
    for a centred ray), y = (-d) x x (image up), axis = cos(theta) x + sin(theta) y; ``up`` (3,)
    is the world direction of the image's -y axis.
    """
    d = np.asarray(d, np.float32)
    xs = normalize(np.cross(d, np.asarray(up, np.float32)[None, :]))
    ys = np.cross(-d, xs)
    th = np.radians(theta_deg)
    return (xs * np.float32(np.cos(th)) + ys * np.float32(np.sin(th))).astype(np.float32)


def analyzer_projection(field: np.ndarray, axis: np.ndarray | None) -> np.ndarray:
    """Intensity an ideal linear analyzer of ``axis`` passes of a field (..., 3): (E.a)^2, or |E|^2 with none."""
    if axis is None:
        return np.einsum("...i,...i->...", field, field)
    return np.einsum("...i,...i->...", field, axis) ** 2
