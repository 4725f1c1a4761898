"""Diffuse albedo and specular intensity from the full-on images, normalised by the dome.

Albedo: a Lambertian point with normal n at p under the full pattern of the cross group has
radiance ``rho/pi * E(n, p)`` with ``E = sum_l I_l max(0, n.omega_l)/d_l^2`` the irradiance of
the dome's LEDs; :class:`~diffcap.recover.photometric.normals.DomeResponse` tabulates ``E/pi`` (with its
first-order change in p), so ``rho = D_full / T(n, p)``.

Specular intensity: the specular radiance under the full pattern is modelled as a uniform dome
of radiance ``L_eq = sum_l I_l / (R^2 Omega)`` (Omega the solid angle the units cover, the
Fibonacci lattice being equal-area) times the directional albedo ``A(mu_o)`` of the reference
lobe (GGX of roughness ``alpha_ref``, Fresnel of IOR ``ior``, Smith shadowing, Mitsuba's
``roughplastic`` specular term), so ``rho_s = S_full / (L_eq A(n.v))`` and 1.0 means the
reference dielectric. Errors: true roughness different from ``alpha_ref`` (A changes), lobes cut
by the dome's edge, the LEDs' discreteness for narrow lobes.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from ...core.optics import specular_brdf_cos
from ...stage.config import SubframeSpec
from ...stage.schedule import led_intensities


def albedo_from_full(D_full: np.ndarray, T_full: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """rho (M, C) = D_full (M, C) / T (M, C): diffuse radiance over the predicted radiance for rho = 1."""
    return (D_full / np.maximum(T_full, eps)).astype(np.float32)


@functools.lru_cache(maxsize=16)
def directional_albedo_table(alpha: float, ior: float, n_mu: int = 64, n_theta: int = 256,
                             n_phi: int = 256) -> np.ndarray:
    """float64 (n_mu,) A(mu_o) = integral of f_s cos_i over the hemisphere, mu_o = (i + 0.5)/n_mu."""
    mus = (np.arange(n_mu) + 0.5) / n_mu
    th = (np.arange(n_theta) + 0.5) / n_theta * (math.pi / 2)
    ph = (np.arange(n_phi) + 0.5) / n_phi * 2 * math.pi
    T, P = np.meshgrid(th, ph, indexing="ij")
    wi = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    dw = np.sin(T) * (math.pi / 2 / n_theta) * (2 * math.pi / n_phi)
    n = np.array([0.0, 0.0, 1.0])
    out = np.zeros(n_mu)
    for k, mu in enumerate(mus):
        wo = np.array([math.sqrt(max(0.0, 1 - mu * mu)), 0.0, mu])
        out[k] = float((specular_brdf_cos(n, wi, wo, alpha, ior) * dw).sum())
    return out


def directional_albedo(mu: np.ndarray, alpha: float, ior: float) -> np.ndarray:
    """A(mu) of the reference lobe, linearly interpolated from :func:`directional_albedo_table`."""
    tab = directional_albedo_table(float(alpha), float(ior))
    n_mu = len(tab)
    return np.interp(np.clip(mu, 0.0, 1.0), (np.arange(n_mu) + 0.5) / n_mu, tab).astype(np.float32)


def dome_solid_angle(dome, n: int = 200_000) -> float:
    """Solid angle (sr) of the directions the dome's units cover: the front hemisphere above the elevation cut."""
    min_el = math.radians(dome.config.lights.min_elevation_deg)
    # fraction of the z >= 0 hemisphere with elevation asin(y) >= min_el (uniform in y on a sphere)
    y0 = max(-1.0, math.sin(min_el))
    return 2 * math.pi * (1.0 - y0) / 2.0


def equivalent_radiance(dome, group: str) -> float:
    """L_eq (W / (m^2 sr)) of the group's full pattern spread uniformly over the dome's solid angle."""
    I = led_intensities(dome, SubframeSpec("full", group))
    R = dome.config.lights.radius
    return float(I.sum() / (R * R * dome_solid_angle(dome)))


def specular_intensity(S_full: np.ndarray, n: np.ndarray, v: np.ndarray, L_eq: float, alpha_ref: float,
                       ior: float, min_mu: float = 0.05) -> np.ndarray:
    """rho_s (M,) from the grey specular radiance under the full pattern (M,), normals and view directions (M, 3)."""
    mu = np.einsum("mi,mi->m", n, v)
    A = directional_albedo(mu, alpha_ref, ior)
    return np.where(mu > min_mu, S_full / np.maximum(L_eq * A, 1e-12), 0.0).astype(np.float32)
