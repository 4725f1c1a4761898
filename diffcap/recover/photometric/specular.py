"""The dome's specular response, summed over its LEDs, and the specular estimates that invert it.

The closed forms of :mod:`albedo` (a uniform dome of radiance ``L_eq``) and :mod:`normals`
(``w`` = the lobe's centroid is the mirror direction) hold for a narrow lobe inside a full,
dense sphere of light. Skin's lobe (GGX alpha ~0.3-0.4) spans tens of degrees: on FaStage's
front hemisphere of discrete units it is cut by the rim, sampled by a few dozen LEDs, weighted
by Fresnel, shadowing and cos(theta_l), and seen through the lat/lon polarizers, which are
parallel to the camera's analyzer only approximately. All of that biases both the intensity
(measured: -40 % on a static ICT head at demo size) and the normal (15-19 deg).

This module predicts, for a normal n, a view v and a point p, the *separated* specular radiance
(parallel group minus cross group, through the camera's analyzer, divided by the LED polarizer
transmission as :func:`samples.recover_samples` divides the images) of the reference lobe
(rho_s = 1, GGX ``alpha``, Fresnel of ``ior``) under the 7 patterns, with the capture model of
diffcap.capture.fast (disk LEDs, ideal linear polarizers, s/p Fresnel amplitudes on the
microfacet). Recovery then

- refines the specular normal by a fixed-point iteration: the normal whose predicted gradient
  direction matches the measured one (:func:`refine_specular_normals`);
- divides the measured full-pattern specular by the predicted one for rho_s
  (:func:`specular_intensity_dome`).

What remains is the reference lobe's roughness against the true one (``alpha_ref``) and
occlusion of LEDs (not modelled). Arrays: M samples, float32 (M, 3) vectors, world frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...stage.config import SubframeSpec
from ...stage.schedule import led_intensities
from ...core.optics import analyzer_projection, fresnel_amplitudes, ggx_d, normalize, smith_g1
from .normals import AXES_PAIRS

PATTERNS = ("full", "gx", "gy", "gz", "gxc", "gyc", "gzc")


@dataclass(frozen=True)
class DomeLeds:
    """The lit LEDs of one polarization group and their pattern weights.

    Fields:
        pos: float32 (L, 3) positions, metres; nrm: float32 (L, 3) emitting directions;
        pol: float32 (L, 3) polarizer transmission axes; weights: float32 (L, 7) pattern
        intensities (``PATTERNS`` order), W/sr.
    """

    pos: np.ndarray
    nrm: np.ndarray
    pol: np.ndarray
    weights: np.ndarray


def dome_leds(dome, group: str) -> DomeLeds:
    """The LEDs of ``group`` lit by any of the 7 patterns."""
    W = np.stack([led_intensities(dome, SubframeSpec(p, group)) for p in PATTERNS], 1)
    sel = W.max(1) > 0
    f = lambda a: np.ascontiguousarray(a[sel], np.float32)  # noqa: E731
    return DomeLeds(f(dome.led_pos), f(dome.led_normal), f(dome.led_pol_axis), f(W))


def group_response(leds: DomeLeds, n: np.ndarray, v: np.ndarray, p: np.ndarray, analyzer: np.ndarray | None | str,
                   alpha: float, ior: float, led_model: str = "disk", chunk: int = 32) -> np.ndarray:
    """Specular radiance (rho_s = 1) of one group's LEDs under the 7 patterns, float32 (7, M).

    Per LED: ``W_k I cos(beta) / d^2 * D G / (4 cos_o) * |a . E_out|^2`` with E_out the LED's
    field after its polarizer (perpendicular to the ray), reflected with the microfacet's s/p
    Fresnel amplitudes (``|E_out|^2`` for ``analyzer=None``; ``analyzer="unpolarized"``: the
    unpolarized Fresnel reflectance (R_s + R_p) / 2 of an unpolarized LED); no LED polarizer
    loss (recovery divides it out), no occlusion.
    """
    M = n.shape[0]
    acc = np.zeros((M, 7), np.float32)
    cos_o = np.einsum("mi,mi->m", n, v)[:, None]
    for c0 in range(0, len(leds.pos), chunk):
        q = leds.pos[None, c0:c0 + chunk]                      # (1, l, 3)
        dl = q - p[:, None, :]
        d2 = np.einsum("mlk,mlk->ml", dl, dl)
        l = dl / np.sqrt(d2)[..., None]
        cos_l = np.einsum("mlk,mk->ml", l, n)
        E = 1.0 / d2
        if led_model == "disk":
            E = E * np.maximum(-np.einsum("mlk,lk->ml", l, leds.nrm[c0:c0 + chunk]), 0.0)
        h = normalize(l + v[:, None, :])
        cos_h = np.einsum("mlk,mk->ml", h, n)
        hl = np.einsum("mlk,mlk->ml", h, l)
        G = smith_g1(cos_o, alpha, np.einsum("mlk,mk->ml", h, v)) * smith_g1(cos_l, alpha, hl)
        val = ggx_d(cos_h, alpha) * G / (4.0 * np.maximum(cos_o, 1e-6))
        e = leds.pol[None, c0:c0 + chunk]
        ep = normalize(e - l * np.einsum("mlk,mlk->ml", e, l)[..., None])
        vv = np.broadcast_to(v[:, None, :], l.shape)
        s = np.cross(l, vv)
        s = normalize(np.where((np.einsum("mlk,mlk->ml", s, s) > 1e-12)[..., None], s, np.cross(l, ep)))
        p_in = np.cross(s, -l)
        p_out = np.cross(s, vv)
        rs, rp = fresnel_amplitudes(hl, ior)
        Eo = s * (rs * np.einsum("mlk,mlk->ml", ep, s))[..., None] + p_out * (rp * np.einsum("mlk,mlk->ml", ep, p_in))[..., None]
        if isinstance(analyzer, str):
            pol = 0.5 * (rs * rs + rp * rp)
        else:
            pol = analyzer_projection(Eo, None if analyzer is None else analyzer[:, None, :])
        ok = (cos_l > 0) & (cos_o > 0)
        contrib = np.where(ok, E * val * pol, 0.0).astype(np.float32)
        acc += contrib @ leds.weights[c0:c0 + chunk]
    return acc.T


def separated_response(cross: DomeLeds | None, parallel: DomeLeds, n, v, p, analyzer, alpha: float, ior: float,
                       led_model: str = "disk") -> np.ndarray:
    """Predicted separated specular (parallel - cross group) of the reference lobe, float32 (7, M).

    ``cross=None``: ideal separation of unpolarized specular (the parallel group's alone).
    """
    if cross is None:
        return group_response(parallel, n, v, p, "unpolarized", alpha, ior, led_model)
    return (group_response(parallel, n, v, p, analyzer, alpha, ior, led_model)
            - group_response(cross, n, v, p, analyzer, alpha, ior, led_model))


def _halfway(S7: np.ndarray, v: np.ndarray, p: np.ndarray, radius: float) -> np.ndarray:
    w = normalize(np.stack([S7[PATTERNS.index(a)] - S7[PATTERNS.index(b)] for a, b in AXES_PAIRS], -1))
    return normalize(normalize(np.float32(radius) * w - p) + v)


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.where((np.abs(n[:, 0]) < 0.9)[:, None], np.float32([1, 0, 0]), np.float32([0, 1, 0]))
    t1 = normalize(np.cross(n, a))
    return t1, np.cross(n, t1)


def refine_specular_normals(n0: np.ndarray, v: np.ndarray, p: np.ndarray | None, radius: float,
                            cross: DomeLeds | None, parallel: DomeLeds, analyzer, alpha: float, ior: float,
                            led_model: str = "disk", iterations: int = 3, delta: float = 0.02,
                            max_step: float = 0.5) -> np.ndarray:
    """Normals whose predicted specular gradients point where the measured ones do.

    The halfway normal h(n) that the dome's response predicts for a normal n moves less than n
    (a rough lobe on a discrete, cut dome: measured dh/dn ~0.3-0.6 on skin), so a plain
    fixed point converges slowly; each step is Gauss-Newton in the tangent plane of n with
    a per-sample 2 x 2 Jacobian from finite differences (``delta`` radians), the step clamped
    to ``max_step`` radians.

    Args:
        n0: float32 (M, 3) the measured halfway normals (:func:`normals.specular_normals`).
        iterations: Gauss-Newton steps (3 response evaluations each).

    Returns:
        (n, det): float32 (M, 3) refined normals (n0 where a step would turn the normal away
        from v) and float32 (M,) the determinant of dh/dn at the last step: how strongly the
        measurement constrains the normal (near 0: the lobe falls mostly outside the dome or
        between its units, and model errors are amplified ~1/det).
    """
    n = n0.astype(np.float32)
    det = np.zeros(len(n), np.float32)
    pp = np.zeros_like(n) if p is None else p.astype(np.float32)
    h_of = lambda m: _halfway(separated_response(cross, parallel, m, v, pp, analyzer, alpha, ior, led_model),  # noqa: E731
                              v, pp, radius)
    for _ in range(iterations):
        t1, t2 = _tangents(n)
        h0 = h_of(n)
        h1 = h_of(normalize(n + np.float32(delta) * t1))
        h2 = h_of(normalize(n + np.float32(delta) * t2))
        dot = lambda a, b: np.einsum("mi,mi->m", a, b)  # noqa: E731
        r1, r2 = dot(n0 - h0, t1), dot(n0 - h0, t2)
        j11, j12 = dot(h1 - h0, t1) / delta, dot(h2 - h0, t1) / delta
        j21, j22 = dot(h1 - h0, t2) / delta, dot(h2 - h0, t2) / delta
        det = j11 * j22 - j12 * j21
        good = np.abs(det) > 0.05
        dd = np.where(good, det, 1.0)
        a = np.where(good, (j22 * r1 - j12 * r2) / dd, r1)
        b = np.where(good, (-j21 * r1 + j11 * r2) / dd, r2)
        step = np.sqrt(a * a + b * b)
        k = np.minimum(1.0, max_step / np.maximum(step, 1e-12))
        n_new = normalize(n + (k * a)[:, None] * t1 + (k * b)[:, None] * t2)
        n = np.where((dot(n_new, v) > 0.02)[:, None], n_new, n).astype(np.float32)
    return n, np.where(good, det, 0.0).astype(np.float32)


def specular_intensity_dome(S_full: np.ndarray, pred_full: np.ndarray, floor: float) -> np.ndarray:
    """rho_s (M,) = measured / predicted full-pattern specular; 0 where the prediction is below
    ``floor`` (same units; the lobe misses the dome)."""
    ok = pred_full > floor
    return np.where(ok, S_full / np.maximum(pred_full, 1e-20), 0.0).astype(np.float32)
