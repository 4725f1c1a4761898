"""Normals from polarized spherical gradients (Ma et al. 2007), calibrated on the dome's own LEDs.

Diffuse normals. Under the pattern pair gradient ``(1 + w_a)/2`` / complement ``(1 - w_a)/2`` a
Lambertian point's radiance difference is ``rho/pi * sum_l (w_l)_a I_l max(0, n.omega_l)/d_l^2``.
For a continuous, distant, full sphere of light the vector of the three differences is
``(2/3) rho n`` (Ma et al.'s closed form) and normalising it gives n. FaStage's dome is a front
hemisphere of 146 discrete units at a finite radius, so this module tabulates the dome's actual
response instead: for every unit normal n on an octahedral grid, the difference vector
``g(n, p)`` of a Lambertian point at position p lit by the cross group's LEDs, plus its
first-order change with p (near-field LEDs: directions and 1/d^2 falloff change by ~p/R).
Inversion: find n whose predicted ``g(n, p)`` points along the measured one (fixed-point
iteration from Ma's closed form). Colour channels are solved independently.

Specular normals. For a narrow lobe the specular image under the gradient pattern a is
``S_full (1 + w_a)/2`` where w is the unit direction (from the dome centre) of the LED seen in
reflection, so ``w = normalize(S_gx - S_gxc, S_gy - S_gyc, S_gz - S_gzc)``. The reflected ray
from p reaches that LED at ``R w`` (R the dome radius), hence the reflection direction is
``r = normalize(R w - p)`` (exact near-field correction for a mirror), and the normal is the
halfway vector ``normalize(r + v)`` with v the per-pixel direction to the camera. Rough lobes,
lobes cut by the dome's edge and the LEDs' discreteness bias w; ``validate`` measures it.

Array conventions: M flattened samples (pixels or texels); vectors float32 (M, 3), world frame.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ...core.optics import normalize, plane_fraction, polarized_transmission
from ...stage.config import SubframeSpec
from ...stage.schedule import led_intensities

AXES_PAIRS = (("gx", "gxc"), ("gy", "gyc"), ("gz", "gzc"))


def oct_encode(n: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Unit vectors (..., 3) -> octahedral coordinates (..., 2) in [-1, 1]^2 (+z at the centre).

    ``out``: optional float32 (..., 2) array written in place (and returned).
    """
    n = np.asarray(n, np.float32)
    if out is None:
        out = np.empty(n.shape[:-1] + (2,), np.float32)
    a = np.abs(n)
    inv = 1.0 / np.maximum(a[..., 0] + a[..., 1] + a[..., 2], 1e-12)
    np.multiply(n[..., 0], inv, out=out[..., 0])
    np.multiply(n[..., 1], inv, out=out[..., 1])
    back = n[..., 2] < 0
    if back.any():  # fold the lower hemisphere
        x, y = out[..., 0][back], out[..., 1][back]
        out[..., 0][back] = np.copysign(1.0 - np.abs(y), x)
        out[..., 1][back] = np.copysign(1.0 - np.abs(x), y)
    return out


def oct_decode(p: np.ndarray) -> np.ndarray:
    """Octahedral coordinates (..., 2) -> unit vectors (..., 3)."""
    p = np.asarray(p, np.float64)
    z = 1.0 - np.abs(p[..., 0]) - np.abs(p[..., 1])
    xy = np.where((z < 0)[..., None], (1.0 - np.abs(p[..., ::-1])) * np.where(p >= 0, 1.0, -1.0), p)
    return normalize(np.concatenate([xy, z[..., None]], -1))


@dataclass(frozen=True)
class DomeResponse:
    """Tabulated Lambertian response of one polarization group's LEDs (see module docstring).

    Fields:
        grid: G, the octahedral table size.
        table: float32 (G, G, 16): channels 0-2 the difference vector g(n, 0) (rho/pi = 1),
            3 the full-pattern radiance T(n, 0) = E(n)/pi, 4-12 dg/dp (row-major 3x3, per metre),
            13-15 dT/dp.
        radius: dome radius R, metres.
        group: the polarization group tabulated.
        inverse: float32 (G, G, 3): the normal n whose distant-light difference vector g(n, 0)
            points along each octahedral grid direction (the start of the inversion).
    """

    grid: int
    table: np.ndarray
    radius: float
    group: str
    inverse: np.ndarray

    def initial(self, g_dir: np.ndarray) -> np.ndarray:
        """Normals (M, 3) whose distant-light response points along unit directions g_dir (M, 3)."""
        return normalize(_remap_map(self.inverse, *_oct_map(g_dir, self.grid)))

    def lookup(self, n: np.ndarray) -> np.ndarray:
        """Bilinear table values at unit normals float32 (M, 3) -> float32 (M, 16)."""
        return _remap_map(self.table, *_oct_map(n, self.grid))

    def predict(self, n: np.ndarray, p: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(g, T): predicted difference vector (M, 3) and full-pattern radiance (M,) for rho/pi = 1."""
        t = self.lookup(n)
        g, T = t[:, 0:3], t[:, 3]
        if p is not None:
            g = g + near_field_terms(t, p)
            T = T + t[:, 13] * p[:, 0] + t[:, 14] * p[:, 1] + t[:, 15] * p[:, 2]
        return g, T


def near_field_terms(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """J(n) p (M, 3) from table rows t (M, 16) (channels 4-12, row-major dg/dp) and positions p (M, 3)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return np.stack([t[:, 4] * x + t[:, 5] * y + t[:, 6] * z,
                     t[:, 7] * x + t[:, 8] * y + t[:, 9] * z,
                     t[:, 10] * x + t[:, 11] * y + t[:, 12] * z], -1)


_MAP_COLS = 1024
"""cv2.remap maps are (rows, 1024): its maps must stay under 32767 pixels a side"""


def _padded_map(M: int) -> np.ndarray:
    rows = max(1, (M + _MAP_COLS - 1) // _MAP_COLS)
    return np.zeros((rows * _MAP_COLS, 2), np.float32)  # padding samples (0, 0) are dropped


def _oct_map(n: np.ndarray, grid: int) -> tuple[np.ndarray, int]:
    """(cv2 map float32 (rows, cols, 2), M): octahedral pixel coordinates of unit vectors n (M, 3) in a G x G table."""
    M = n.shape[0]
    buf = _padded_map(M)
    o = oct_encode(n, out=buf[:M])
    o *= 0.5
    o += 0.5
    o *= grid
    o -= 0.5
    return buf.reshape(-1, _MAP_COLS, 2), M


def _remap_chunks(table: np.ndarray, mxy: np.ndarray, M: int) -> list[np.ndarray]:
    """Bilinear samples of a (G, G, C) table as float32 (M, <=4) arrays of its 4-channel chunks (no copies)."""
    return [cv2.remap(sub, mxy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
                      ).reshape(mxy.shape[0] * _MAP_COLS, -1)[:M] for _, sub in _table_chunks(table)]


def _remap_map(table: np.ndarray, mxy: np.ndarray, M: int) -> np.ndarray:
    """Bilinear samples float32 (M, C) of a (G, G, C) table at the first M points of a padded map."""
    chunks = _table_chunks(table)
    if len(chunks) == 1:
        r = cv2.remap(chunks[0][1], mxy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return r.reshape(mxy.shape[0] * _MAP_COLS, -1)[:M]
    out = np.empty((M, table.shape[2]), np.float32)
    for c0, sub in chunks:
        r = cv2.remap(sub, mxy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out[:, c0:c0 + sub.shape[2]] = r.reshape(mxy.shape[0] * _MAP_COLS, -1)[:M]
    return out


def _remap_points(table: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (G, G, C) table at pixel coordinates xy (M, 2) (x = column)."""
    M = xy.shape[0]
    buf = _padded_map(M)
    buf[:M] = xy
    return _remap_map(table, buf.reshape(-1, _MAP_COLS, 2), M)


_CHUNKS: dict = {}


def _table_chunks(table: np.ndarray):
    """The table split into contiguous float32 chunks of <= 4 channels (cached per table object)."""
    key = id(table)
    hit = _CHUNKS.get(key)
    if hit is None or hit[0] is not table:
        C = table.shape[2]
        hit = (table, [(c0, np.ascontiguousarray(table[..., c0:c0 + 4], dtype=np.float32)) for c0 in range(0, C, 4)])
        if len(_CHUNKS) > 32:
            _CHUNKS.clear()
        _CHUNKS[key] = hit
    return hit[1]


def lambert_response(dome, group: str, normals: np.ndarray, p: np.ndarray, led_model: str = "point",
                     patterns=("full", "gx", "gxc", "gy", "gyc", "gz", "gzc"),
                     fresnel_ior: float | None = None) -> dict[str, np.ndarray]:
    """Exact sum over LEDs: radiance (rho/pi = 1) of Lambertian points under each pattern.

    Args:
        normals: float (M, 3) unit normals; p: float (3,) or (M, 3) positions, metres.
        led_model: ``point`` (isotropic) or ``disk`` (one-sided, cosine emission toward the centre).
        fresnel_ior: if given, weight each LED by its Fresnel transmission into a dielectric of this
            IOR (diffuse under a smooth coat), for the LED's *polarized* light: T_p + (T_s - T_p) q
            with q = (e'.s)^2, e' the LED's polarizer axis projected perpendicular to the ray and
            s the normal of the plane of incidence (the capture's model). The two groups then
            differ, which is what separation must undo (:func:`group_ratio`).

    Returns:
        pattern -> float64 (M,).
    """
    n = np.asarray(normals, np.float32)
    p = np.broadcast_to(np.asarray(p, np.float32), n.shape)
    Wp = np.stack([led_intensities(dome, SubframeSpec(pat, group)) for pat in patterns], 1)  # (L, P)
    sel = Wp.max(1) > 0
    L, Wp, ln = dome.led_pos[sel].astype(np.float32), Wp[sel].astype(np.float32), dome.led_normal[sel].astype(np.float32)
    ax = dome.led_pol_axis[sel].astype(np.float32)
    acc = np.zeros((len(n), len(patterns)))
    for c0 in range(0, len(L), 64):
        val = _lambert_terms(L[c0:c0 + 64], ln[c0:c0 + 64], ax[c0:c0 + 64], n, p, led_model, fresnel_ior)
        acc += (val @ Wp[c0:c0 + 64]).astype(np.float64)
    return {pat: acc[:, i] / math.pi for i, pat in enumerate(patterns)}


def _lambert_terms(L: np.ndarray, ln: np.ndarray, ax: np.ndarray, n: np.ndarray, p: np.ndarray, led_model: str,
                   fresnel_ior: float | None) -> np.ndarray:
    """float32 (M, l): each LED's (unit intensity, times pi) Lambertian radiance at points p with normals n
    (the summand of :func:`lambert_response`; LED positions L, emitting normals ln, polarizer axes ax: (l, 3))."""
    d = L[None, :, :] - p[:, None, :]
    d2 = np.einsum("mlk,mlk->ml", d, d)
    inv = 1.0 / np.sqrt(d2)
    cos = np.einsum("mlk,mk->ml", d, n) * inv
    val = np.maximum(cos, 0.0) / d2
    if fresnel_ior is not None:
        l = d * inv[..., None]
        e = ax[None, :, :]
        ep = e - l * np.einsum("mlk,mlk->ml", l, e)[..., None]
        q = plane_fraction(ep, np.cross(n[:, None, :], l), min_s2=1e-10)
        val = val * polarized_transmission(cos, q, fresnel_ior)
    if led_model == "disk":
        val = val * np.maximum(-np.einsum("mlk,lk->ml", d, ln) * inv, 0.0)
    return val.astype(np.float32)


def shadowed_response(leds, hidden: np.ndarray, n: np.ndarray, p: np.ndarray, led_model: str,
                      fresnel_ior: float | None, chunk: int = 64) -> np.ndarray:
    """float32 (M, 4): the part of the table's prediction (difference vector g, full pattern T; rho/pi = 1)
    that the LEDs hidden from each point would have added.

    Args:
        leds: the group's :class:`diffcap.recover.photometric.specular.DomeLeds` (pattern weights in
            ``PATTERNS`` order: full, gx, gy, gz, gxc, gyc, gzc).
        hidden: float32 (M, L) 1 where LED l is occluded from point m (1 - visibility).
        n: float32 (M, 3) unit normals; p: float32 (M, 3) positions, metres.
    """
    W = leds.weights
    Wg = np.stack([W[:, 1] - W[:, 4], W[:, 2] - W[:, 5], W[:, 3] - W[:, 6], W[:, 0]], 1).astype(np.float32)
    acc = np.zeros((len(n), 4), np.float32)
    for c0 in range(0, len(leds.pos), chunk):
        h = hidden[:, c0:c0 + chunk]
        q = leds.pos[c0:c0 + chunk]
        # only the samples with a hidden LED above their tangent plane (most hidden LEDs are below it)
        up = np.einsum("lk,mk->ml", q, n) > (np.einsum("mk,mk->m", p, n))[:, None]
        rows = np.flatnonzero((up & (h > 0)).any(1))
        if not rows.size:
            continue
        val = _lambert_terms(q, leds.nrm[c0:c0 + chunk], leds.pol[c0:c0 + chunk], n[rows], p[rows], led_model,
                             fresnel_ior)
        acc[rows] += (val * h[rows]) @ Wg[c0:c0 + chunk]
    return acc * np.float32(1.0 / math.pi)


def _diff_and_full(resp: dict[str, np.ndarray]) -> np.ndarray:
    g = np.stack([resp[a] - resp[b] for a, b in AXES_PAIRS], -1)
    return np.concatenate([g, resp["full"][:, None]], -1)


@functools.lru_cache(maxsize=8)
def _cached_response(dome, group: str, grid: int, led_model: str, delta: float, fresnel_ior) -> DomeResponse:
    j, i = np.meshgrid(np.arange(grid), np.arange(grid))
    oc = np.stack([(j + 0.5) / grid * 2 - 1, (i + 0.5) / grid * 2 - 1], -1).reshape(-1, 2)
    n = oct_decode(oc)
    base = _diff_and_full(lambert_response(dome, group, n, np.zeros(3), led_model, fresnel_ior=fresnel_ior))
    jac = np.zeros((len(n), 4, 3))
    for a in range(3):
        e = np.zeros(3)
        e[a] = delta
        plus = _diff_and_full(lambert_response(dome, group, n, e, led_model, fresnel_ior=fresnel_ior))
        minus = _diff_and_full(lambert_response(dome, group, n, -e, led_model, fresnel_ior=fresnel_ior))
        jac[:, :, a] = (plus - minus) / (2 * delta)
    table = np.concatenate([base[:, 0:3], base[:, 3:4], jac[:, 0:3, :].reshape(-1, 9), jac[:, 3, :]], 1)
    resp = DomeResponse(grid, table.reshape(grid, grid, 16).astype(np.float32),
                        float(dome.config.lights.radius), group, np.zeros((grid, grid, 3), np.float32))
    return DomeResponse(resp.grid, resp.table, resp.radius, group, _inverse_table(resp, n))


@functools.lru_cache(maxsize=8)
def _cached_ratio(dome, cross: str, parallel: str, grid: int, led_model: str, fresnel_ior) -> np.ndarray:
    j, i = np.meshgrid(np.arange(grid), np.arange(grid))
    n = oct_decode(np.stack([(j + 0.5) / grid * 2 - 1, (i + 0.5) / grid * 2 - 1], -1).reshape(-1, 2))
    pats = ("full", "gx", "gy", "gz", "gxc", "gyc", "gzc")
    a = lambert_response(dome, cross, n, np.zeros(3), led_model, pats, fresnel_ior)
    b = lambert_response(dome, parallel, n, np.zeros(3), led_model, pats, fresnel_ior)
    r = np.stack([np.where(a[p] > 1e-9, b[p] / np.maximum(a[p], 1e-12), 1.0) for p in pats], -1)
    return r.reshape(grid, grid, 7).astype(np.float32)


def group_ratio(dome, cross: str, parallel: str, grid: int, led_model: str, fresnel_ior: float | None):
    """float32 (G, G, 7) octahedral table of (parallel-group / cross-group) Lambertian diffuse per pattern.

    With polarization-dependent Fresnel transmission the two groups' diffuse images differ by a
    few percent at oblique light; ``parallel - ratio * cross`` then removes the diffuse exactly.
    """
    return _cached_ratio(dome, cross, parallel, int(grid), led_model, None if fresnel_ior is None else float(fresnel_ior))


def lookup_table(table: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Bilinear values (M, C) of an octahedral (G, G, C) table at unit vectors (M, 3)."""
    G = table.shape[0]
    return _remap_points(table, (oct_encode(n) * 0.5 + 0.5) * G - 0.5)


def _inverse_table(resp: "DomeResponse", grid_dirs: np.ndarray, iterations: int = 60) -> np.ndarray:
    """Invert g(n, 0) on the grid directions: nearest forward sample, then fixed-point refinement."""
    from scipy.spatial import cKDTree

    fine = 3 * resp.grid
    j, i = np.meshgrid(np.arange(fine), np.arange(fine))
    n_f = oct_decode(np.stack([(j + 0.5) / fine * 2 - 1, (i + 0.5) / fine * 2 - 1], -1).reshape(-1, 2))
    g_f, _ = resp.predict(n_f.astype(np.float32), None)
    ok = np.linalg.norm(g_f, axis=1) > 1e-6
    tree = cKDTree(normalize(g_f[ok]))
    target = grid_dirs.astype(np.float32)
    _, idx = tree.query(target)
    n = n_f[ok][idx].astype(np.float32)
    for _ in range(iterations):
        g, _ = resp.predict(n, None)
        n = normalize(n + 0.7 * (target - normalize(g)))
    return n.reshape(resp.grid, resp.grid, 3).astype(np.float32)


def dome_response(dome, group: str, grid: int = 96, led_model: str = "point", delta: float = 0.02,
                  fresnel_ior: float | None = None) -> DomeResponse:
    """The (cached) :class:`DomeResponse` of ``group``'s LEDs; ``delta``: finite-difference step in p, metres."""
    return _cached_response(dome, group, int(grid), led_model, float(delta),
                            None if fresnel_ior is None else float(fresnel_ior))


def diffuse_normals(D: dict[str, np.ndarray], resp: DomeResponse, p: np.ndarray | None = None,
                    iterations: int = 2, full: bool = False, shadowed=None):
    """Per-channel diffuse normals from separated diffuse images of the six gradient patterns.

    Args:
        D: pattern name (``gx``.. ``gzc``) -> float32 (M, C) diffuse radiance (C colour channels).
        resp: the response table of the group the diffuse images come from.
        p: float32 (M, 3) surface positions (metres) for the near-field term, or None (p = 0).
        iterations: correction steps after the inverse-table start (each: subtract the predicted
            near-field term J(n) p and add back the light of the hidden LEDs, both scaled to the
            measurement, and invert the distant-light table again); 0 = Ma et al.'s closed form
            (distant full-sphere lighting, no table).
        shadowed: optional callable, normals float32 (M C, 3) (sample-major, channel-minor) ->
            float32 (M C, 4), the (g, T) that the LEDs hidden from each point would add at those
            normals (:func:`shadowed_response`); None: every LED is visible.

    Returns:
        float32 (M, C, 3) unit normals, world frame; with ``full`` also the predicted full-pattern
        radiance T(n, p) for rho/pi = 1 of the visible LEDs, float32 (M, C) (from the last table lookup).
    """
    g_meas = np.stack([D[a] - D[b] for a, b in AXES_PAIRS], -1)  # (M, C, 3)
    M, C, _ = g_meas.shape
    target = normalize(g_meas.reshape(M * C, 3))
    pp = None if p is None else np.repeat(np.asarray(p, np.float32), C, axis=0)
    n = resp.initial(target) if iterations > 0 else target
    t = sh = None
    if (pp is not None or shadowed is not None) and iterations > 0:
        g_m = g_meas.reshape(M * C, 3)
        mag = np.sqrt(np.einsum("mi,mi->m", g_m, g_m))
        Jp = np.zeros((M * C, 3), np.float32)
        for _ in range(iterations):
            # remove the near-field term predicted at the current normal and add back what the
            # hidden LEDs would give (both scaled to the measurement), then invert the
            # distant-light response exactly with the inverse table.
            # t: the table's 16 channels as four (MC, 4) chunks (0-2 g, 3 T, 4-12 dg/dp, 13-15 dT/dp)
            t = _remap_chunks(resp.table, *_oct_map(n, resp.grid))
            c0, c1, c2, c3 = t
            if pp is not None:
                x, y, z = pp[:, 0], pp[:, 1], pp[:, 2]
                np.add(c1[:, 0] * x + c1[:, 1] * y, c1[:, 2] * z, out=Jp[:, 0])  # = near_field_terms
                np.add(c1[:, 3] * x + c2[:, 0] * y, c2[:, 1] * z, out=Jp[:, 1])
                np.add(c2[:, 2] * x + c2[:, 3] * y, c3[:, 0] * z, out=Jp[:, 2])
            corr = Jp
            if shadowed is not None:
                sh = shadowed(n)
                corr = Jp - sh[:, 0:3]
            gp = c0[:, 0:3] + corr
            k = mag / np.maximum(np.sqrt(np.einsum("mi,mi->m", gp, gp)), 1e-20)
            n_new = resp.initial(normalize(g_m - k[:, None] * corr))
            if shadowed is not None:
                # the hidden LEDs' light moves with n too, so the plain step falls short by about the
                # hidden share s of the irradiance: over-relax by 1 / (1 - s) (s capped at 0.75)
                T_all = c0[:, 3] if pp is None else c0[:, 3] + c3[:, 1] * pp[:, 0] + c3[:, 2] * pp[:, 1] + c3[:, 3] * pp[:, 2]
                s_h = np.clip(sh[:, 3] / np.maximum(T_all, 1e-20), 0.0, 0.75)
                n_new = normalize(n + (np.float32(1.0) / (np.float32(1.0) - s_h))[:, None] * (n_new - n))
            n = n_new.astype(np.float32)
    n = n.reshape(M, C, 3).astype(np.float32)
    if not full:
        return n
    if t is None:
        _, T = resp.predict(n.reshape(-1, 3), pp)
    else:  # the last lookup's normal differs from n by the last (sub-0.1 degree) correction
        c0, c3 = t[0], t[3]
        T = c0[:, 3] if pp is None else c0[:, 3] + c3[:, 1] * pp[:, 0] + c3[:, 2] * pp[:, 1] + c3[:, 3] * pp[:, 2]
        if sh is not None:
            T = T - sh[:, 3]
    return n, T.reshape(M, C).astype(np.float32)


def specular_directions(S: dict[str, np.ndarray]) -> np.ndarray:
    """Unit directions w (M, 3) of the LEDs seen in specular reflection, from grey specular images (M,)."""
    return normalize(np.stack([S[a] - S[b] for a, b in AXES_PAIRS], -1)).astype(np.float32)


def specular_normals(S: dict[str, np.ndarray], v: np.ndarray, p: np.ndarray | None, radius: float,
                     near_field: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Specular normals as halfway vectors of the reflection direction and the view direction.

    Args:
        S: pattern -> float32 (M,) specular radiance (channel mean).
        v: float32 (M, 3) unit directions from the surface point to the camera centre.
        p: float32 (M, 3) surface positions, metres (None: p = 0).
        radius: dome radius R, metres.
        near_field: use r = normalize(R w - p); otherwise r = w (distant lights).

    Returns:
        (n, w): float32 (M, 3) normals and the dome directions w (for validity checks).
    """
    w = specular_directions(S)
    if near_field and p is not None:
        r = normalize(np.float32(radius) * w - p)
    else:
        r = w
    return normalize(r + v).astype(np.float32), w


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors a and b (..., 3), float64 (...)."""
    c = np.clip(np.einsum("...i,...i->...", np.asarray(a, np.float64), np.asarray(b, np.float64)), -1.0, 1.0)
    return np.degrees(np.arccos(c))
