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

LEDs the face hides from a point are taken out through ``visible`` (:mod:`visibility`, shadow rays
against the frame's geometry). What remains is the reference lobe's roughness against the true one
(``alpha_ref``). Arrays: M samples, float32 (M, 3) vectors, world frame.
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
                   alpha: float, ior: float, led_model: str = "disk", chunk: int = 48,
                   visible: np.ndarray | None = None) -> np.ndarray:
    """Specular radiance (rho_s = 1) of one group's LEDs under the 7 patterns, float32 (7, M).

    Per LED: ``W_k I cos(beta) / d^2 * D G / (4 cos_o) * |a . E_out|^2`` with E_out the LED's
    field after its polarizer (perpendicular to the ray), reflected with the microfacet's s/p
    Fresnel amplitudes (``|E_out|^2`` for ``analyzer=None``; ``analyzer="unpolarized"``: the
    unpolarized Fresnel reflectance (R_s + R_p) / 2 of an unpolarized LED); no LED polarizer
    loss (recovery divides it out); occlusion by ``visible``, float32 (M, L) LED visibility
    (:mod:`visibility`; None: every LED visible). Written per vector component on (M, l)
    float32 arrays (the (M, l, 3) einsum form was ~4x slower).
    """
    f32 = np.float32
    M = n.shape[0]
    acc = np.zeros((M, 7), np.float32)
    col = lambda a, k: np.ascontiguousarray(a[:, k], np.float32)[:, None]  # noqa: E731
    nx, ny, nz = col(n, 0), col(n, 1), col(n, 2)
    vx, vy, vz = col(v, 0), col(v, 1), col(v, 2)
    px, py, pz = col(p, 0), col(p, 1), col(p, 2)
    cos_o = nx * vx + ny * vy + nz * vz                                   # (M, 1)
    pol_mode = analyzer if isinstance(analyzer, str) else ("none" if analyzer is None else "analyzer")
    if pol_mode == "analyzer":
        ax, ay, az = col(analyzer, 0), col(analyzer, 1), col(analyzer, 2)
    a2 = f32(alpha * alpha)
    g_o = f32(2.0) / (f32(1.0) + np.sqrt(f32(1.0) + a2 * np.maximum(f32(1.0) - cos_o * cos_o, 0)
                                         / np.maximum(cos_o * cos_o, f32(1e-12))))
    for c0 in range(0, len(leds.pos), chunk):
        q = leds.pos[c0:c0 + chunk]
        lx, ly, lz = q[None, :, 0] - px, q[None, :, 1] - py, q[None, :, 2] - pz   # (M, l)
        d2 = lx * lx + ly * ly + lz * lz
        inv = f32(1.0) / np.sqrt(d2)
        lx *= inv; ly *= inv; lz *= inv  # noqa: E702
        E = inv * inv
        if led_model == "disk":
            ln = leds.nrm[c0:c0 + chunk]
            E = E * np.maximum(-(lx * ln[None, :, 0] + ly * ln[None, :, 1] + lz * ln[None, :, 2]), f32(0.0))
        cos_l = lx * nx + ly * ny + lz * nz
        hx, hy, hz = lx + vx, ly + vy, lz + vz
        hn = f32(1.0) / np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), f32(1e-12))
        hx *= hn; hy *= hn; hz *= hn  # noqa: E702
        cos_h = hx * nx + hy * ny + hz * nz
        hl = hx * lx + hy * ly + hz * lz                                   # = h.v
        c2 = cos_h * cos_h
        den = c2 * (a2 - f32(1.0)) + f32(1.0)
        D = np.where(cos_h > 0, a2 / (f32(math.pi) * den * den), f32(0.0))
        cl2 = np.maximum(cos_l * cos_l, f32(1e-12))
        g_l = f32(2.0) / (f32(1.0) + np.sqrt(f32(1.0) + a2 * np.maximum(f32(1.0) - cl2, 0) / cl2))
        # Fresnel amplitudes on the microfacet (cos = h.l)
        cc = np.clip(hl, 0.0, 1.0)
        ct = np.sqrt(np.maximum(f32(1.0) - (f32(1.0) - cc * cc) / f32(ior * ior), f32(0.0)))
        rs = (cc - f32(ior) * ct) / np.maximum(cc + f32(ior) * ct, f32(1e-12))
        rp = (f32(ior) * cc - ct) / np.maximum(f32(ior) * cc + ct, f32(1e-12))
        if pol_mode == "unpolarized":
            pol = f32(0.5) * (rs * rs + rp * rp)
        else:
            e = leds.pol[c0:c0 + chunk]
            el = e[None, :, 0] * lx + e[None, :, 1] * ly + e[None, :, 2] * lz
            ex, ey, ez = e[None, :, 0] - lx * el, e[None, :, 1] - ly * el, e[None, :, 2] - lz * el
            en = f32(1.0) / np.maximum(np.sqrt(ex * ex + ey * ey + ez * ez), f32(1e-12))
            ex *= en; ey *= en; ez *= en  # noqa: E702
            sx, sy, sz = ly * vz - lz * vy, lz * vx - lx * vz, lx * vy - ly * vx   # s = l x v
            s2 = sx * sx + sy * sy + sz * sz
            alt = s2 <= 1e-12  # l parallel to v: any plane; use l x e'
            sx = np.where(alt, ly * ez - lz * ey, sx)
            sy = np.where(alt, lz * ex - lx * ez, sy)
            sz = np.where(alt, lx * ey - ly * ex, sz)
            sn = f32(1.0) / np.maximum(np.sqrt(sx * sx + sy * sy + sz * sz), f32(1e-12))
            sx *= sn; sy *= sn; sz *= sn  # noqa: E702
            # p_in = s x (-l), p_out = s x v
            pix, piy, piz = -(sy * lz - sz * ly), -(sz * lx - sx * lz), -(sx * ly - sy * lx)
            pox, poy, poz = sy * vz - sz * vy, sz * vx - sx * vz, sx * vy - sy * vx
            a_s = rs * (ex * sx + ey * sy + ez * sz)
            a_p = rp * (ex * pix + ey * piy + ez * piz)
            Ox, Oy, Oz = sx * a_s + pox * a_p, sy * a_s + poy * a_p, sz * a_s + poz * a_p
            if pol_mode == "analyzer":
                t = Ox * ax + Oy * ay + Oz * az
                pol = t * t
            else:
                pol = Ox * Ox + Oy * Oy + Oz * Oz
        ok = (cos_l > 0) & (cos_o > 0) & (hl > 0)
        val = D * g_o * g_l / (f32(4.0) * np.maximum(cos_o, f32(1e-6)))
        contrib = np.where(ok, E * val * pol, f32(0.0)).astype(np.float32)
        if visible is not None:
            contrib *= visible[:, c0:c0 + chunk]
        acc += contrib @ leds.weights[c0:c0 + chunk]
    return acc.T


def separated_response(cross: DomeLeds | None, parallel: DomeLeds, n, v, p, analyzer, alpha: float, ior: float,
                       led_model: str = "disk", visible: tuple | None = None) -> np.ndarray:
    """Predicted separated specular (parallel - cross group) of the reference lobe, float32 (7, M).

    ``cross=None``: ideal separation of unpolarized specular (the parallel group's alone).
    ``visible``: (cross, parallel) float32 (M, L) LED visibility of each group, or None.
    """
    vc, vp = (None, None) if visible is None else visible
    if cross is None:
        return group_response(parallel, n, v, p, "unpolarized", alpha, ior, led_model, visible=vp)
    return (group_response(parallel, n, v, p, analyzer, alpha, ior, led_model, visible=vp)
            - group_response(cross, n, v, p, analyzer, alpha, ior, led_model, visible=vc))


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
                            max_step: float = 0.5, visible: tuple | None = None) -> np.ndarray:
    """Normals whose predicted specular gradients point where the measured ones do.

    The halfway normal h(n) that the dome's response predicts for a normal n moves less than n
    (a rough lobe on a discrete, cut dome: measured dh/dn ~0.3-0.6 on skin), so a plain
    fixed point converges slowly; each step is Gauss-Newton in the tangent plane of n with
    a per-sample 2 x 2 Jacobian from finite differences (``delta`` radians), the step clamped
    to ``max_step`` radians.

    Args:
        n0: float32 (M, 3) the measured halfway normals (:func:`normals.specular_normals`).
        iterations: Gauss-Newton steps (3 response evaluations each).
        visible: (cross, parallel) float32 (M, L) LED visibility (:func:`separated_response`), or None.

    Returns:
        (n, det): float32 (M, 3) refined normals (n0 where a step would turn the normal away
        from v) and float32 (M,) the determinant of dh/dn at the last step: how strongly the
        measurement constrains the normal (near 0: the lobe falls mostly outside the dome or
        between its units, and model errors are amplified ~1/det).
    """
    n = n0.astype(np.float32)
    det = np.zeros(len(n), np.float32)
    pp = np.zeros_like(n) if p is None else p.astype(np.float32)
    h_of = lambda m: _halfway(separated_response(cross, parallel, m, v, pp, analyzer, alpha, ior, led_model,  # noqa: E731
                                                 visible),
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
