"""A physiologically based skin albedo model: melanin and haemoglobin -> linear RGB.

Two layers (after the layered skin models of Donner & Jensen 2006 and Jimenez et al. 2010,
simplified): an epidermis whose melanin absorbs light on the way in and out, over a dermis
whose blood absorbs and whose collagen scatters, reflected with the Kubelka-Munk infinite
layer formula R_inf = 1 + K/S - sqrt((K/S)^2 + 2K/S), K = 2 mu_a, S = mu_s'.
The spectral reflectance (380-780 nm, 10 nm) goes to CIE XYZ under D65 and then to linear
sRGB with colour-science, so the result is the diffuse albedo rho_d of docs/NOTATION.md.

Absorption spectra: melanin mu_a = 6.6e11 lambda^-3.33 cm^-1 (Jacques); baseline skin
absorption 0.244 + 85.3 exp(-(lambda - 154)/66.2) cm^-1; haemoglobin molar extinction rounded
from S. Prahl's compilation (OMLC) at 20 nm steps; dermal reduced scattering
46 (lambda/500)^-1.42 cm^-1 (Jacques 2013). The values are rounded, plausible inputs for
synthetic ground truth, not a measurement device.
"""
from __future__ import annotations

import functools

import numpy as np

WAVELENGTHS = np.arange(380, 781, 10, dtype=np.float64)
_HB_NM = np.arange(380, 781, 20, dtype=np.float64)
# cm^-1 / (mol/L), rounded
_EPS_HBO2 = np.array([1.2e5, 2.7e5, 4.8e5, 1.0e5, 4.4e4, 3.3e4, 2.1e4, 2.4e4, 5.3e4, 3.3e4, 5.0e4, 3.2e3,
                      9.4e2, 4.4e2, 3.2e2, 2.8e2, 2.9e2, 3.5e2, 4.5e2, 5.9e2, 7.1e2])
_EPS_HB = np.array([1.6e5, 2.2e5, 3.3e5, 4.1e5, 2.3e4, 1.6e4, 2.0e4, 3.2e4, 4.7e4, 5.3e4, 3.7e4, 1.5e4,
                    6.5e3, 4.3e3, 3.2e3, 2.4e3, 1.8e3, 1.4e3, 1.2e3, 1.5e3, 1.1e3])
HB_G_PER_L = 150.0  # haemoglobin in whole blood
HB_G_PER_MOL = 64500.0

#: Axes of the albedo lookup table (fractions).
MELANIN_RANGE = (0.002, 0.6)
BLOOD_RANGE = (0.001, 0.15)
LUT_SIZE = 64


def reflectance(melanin: np.ndarray, blood: np.ndarray, oxygenation: float = 0.75,
                epidermis_cm: float = 0.005) -> np.ndarray:
    """Spectral diffuse reflectance float64 (..., 41) on :data:`WAVELENGTHS`.

    Args:
        melanin: epidermal melanin volume fraction (...,), ~0.01 (very fair) to 0.5 (very dark).
        blood: dermal blood volume fraction (...,), ~0.002 to 0.1.
        oxygenation: fraction of oxygenated haemoglobin.
        epidermis_cm: epidermis thickness.
    """
    lam = WAVELENGTHS
    m = np.asarray(melanin, np.float64)[..., None]
    b = np.asarray(blood, np.float64)[..., None]
    mu_mel = 6.6e11 * lam ** -3.33
    mu_base = 0.244 + 85.3 * np.exp(-(lam - 154.0) / 66.2)
    mu_epi = m * mu_mel + (1 - m) * mu_base
    t_epi = np.exp(-2.0 * mu_epi * epidermis_cm)  # in and out
    eps = oxygenation * np.interp(lam, _HB_NM, _EPS_HBO2) + (1 - oxygenation) * np.interp(lam, _HB_NM, _EPS_HB)
    mu_blood = np.log(10.0) * eps * HB_G_PER_L / HB_G_PER_MOL
    mu_derm = b * mu_blood + (1 - b) * mu_base
    s = 46.0 * (lam / 500.0) ** -1.42
    ks = 2.0 * mu_derm / s
    r_derm = 1.0 + ks - np.sqrt(ks * ks + 2.0 * ks)
    fresnel_t = 0.95  # two air/skin transmissions at IOR ~1.4, diffuse average
    return fresnel_t * t_epi * r_derm


def spectra_to_linear_rgb(spectra: np.ndarray) -> np.ndarray:
    """Reflectance spectra (..., 41) on :data:`WAVELENGTHS` -> linear sRGB float64 (..., 3) under D65."""
    import colour

    shape = colour.SpectralShape(380, 780, 10)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    ill = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)
    xyz = colour.msds_to_XYZ(np.asarray(spectra, np.float64), cmfs, ill, method="Integration", shape=shape) / 100.0
    return np.asarray(colour.XYZ_to_RGB(xyz, "sRGB", apply_cctf_encoding=False), np.float64)


def albedo_rgb(melanin, blood, oxygenation: float = 0.75) -> np.ndarray:
    """Linear RGB diffuse albedo float64 (..., 3) of skin with the given fractions (exact spectral path)."""
    return spectra_to_linear_rgb(reflectance(melanin, blood, oxygenation))


@functools.lru_cache(maxsize=4)
def albedo_lut(oxygenation: float = 0.75) -> np.ndarray:
    """float32 (LUT_SIZE, LUT_SIZE, 3): linear RGB over log-spaced melanin (rows) x blood (columns)."""
    m = np.geomspace(*MELANIN_RANGE, LUT_SIZE)
    b = np.geomspace(*BLOOD_RANGE, LUT_SIZE)
    return albedo_rgb(m[:, None], b[None, :], oxygenation).astype(np.float32)


def albedo_from_maps(melanin: np.ndarray, blood: np.ndarray, oxygenation: float = 0.75) -> np.ndarray:
    """Per-texel albedo float32 (H, W, 3) from melanin and blood fraction maps float (H, W).

    Bilinear lookup in :func:`albedo_lut` (log axes), so 4K maps take a fraction of a second;
    values outside the LUT ranges are clamped to them.
    """
    import cv2

    lut = albedo_lut(float(oxygenation))
    lm = np.log(np.clip(melanin, *MELANIN_RANGE) / MELANIN_RANGE[0]) / np.log(MELANIN_RANGE[1] / MELANIN_RANGE[0])
    lb = np.log(np.clip(blood, *BLOOD_RANGE) / BLOOD_RANGE[0]) / np.log(BLOOD_RANGE[1] / BLOOD_RANGE[0])
    mx = (lb * (LUT_SIZE - 1)).astype(np.float32)
    my = (lm * (LUT_SIZE - 1)).astype(np.float32)
    out = cv2.remap(lut, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out, 0.0, 1.0).astype(np.float32)
