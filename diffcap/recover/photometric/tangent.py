"""Tangent-space normal maps in Mitsuba's ``normalmap`` convention (docs/MITSUBA_FINDINGS.md).

Mitsuba perturbs the *shading* frame: z = the interpolated vertex normal n_s, x = s =
normalize(dp/du - n_s (n_s . dp/du)) (Gram-Schmidt of the triangle's dp/du), y = t = n_s x s,
and reads n_local = 2 rgb - 1. With OBJ UVs (v up) t points along +v, i.e. the OpenGL (Y+)
convention of docs/NOTATION.md. dp/du is constant per triangle (Mitsuba receives (u, 1 - v),
which leaves dp/du unchanged). Baking with the same frame means a re-render with the map
reproduces the object-space normals (``tests/test_recover_photometric_tangent.py``).
"""
from __future__ import annotations

import numpy as np

from .normals import normalize


def face_dpdu(positions: np.ndarray, faces: np.ndarray, uv: np.ndarray, face_uv: np.ndarray) -> np.ndarray:
    """dp/du per face, float64 (F, 3), from positions (N, 3) and OBJ texture coordinates (T, 2)."""
    P = np.asarray(positions, np.float64)[faces]
    T = np.asarray(uv, np.float64)[face_uv]
    e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
    d1, d2 = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = np.where(np.abs(det) < 1e-20, 1e-20, det)
    return (d2[:, 1:2] * e1 - d1[:, 1:2] * e2) / det[:, None]


def shading_frame(n_shading: np.ndarray, dpdu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, t, n) float32 (M, 3) each: Mitsuba's shading frame from normals (M, 3) and dp/du (M, 3)."""
    n = normalize(np.asarray(n_shading, np.float32))
    d = np.asarray(dpdu, np.float32)
    s = normalize(d - n * np.einsum("mi,mi->m", n, d)[:, None])
    t = np.cross(n, s)
    return s, t, n


def bake(n_object: np.ndarray, n_shading: np.ndarray, dpdu: np.ndarray) -> np.ndarray:
    """Object/world normals (M, 3) -> tangent-space normals float32 (M, 3) in [-1, 1] (z >= 0 clamped)."""
    s, t, n = shading_frame(n_shading, dpdu)
    v = np.asarray(n_object, np.float32)
    loc = np.stack([np.einsum("mi,mi->m", v, s), np.einsum("mi,mi->m", v, t), np.einsum("mi,mi->m", v, n)], -1)
    loc[:, 2] = np.maximum(loc[:, 2], 1e-3)
    return normalize(loc).astype(np.float32)


def unbake(n_tangent: np.ndarray, n_shading: np.ndarray, dpdu: np.ndarray) -> np.ndarray:
    """Tangent-space normals (M, 3) -> object/world normals float32 (M, 3) (what Mitsuba shades with)."""
    s, t, n = shading_frame(n_shading, dpdu)
    a = np.asarray(n_tangent, np.float32)
    return normalize(a[:, 0:1] * s + a[:, 1:2] * t + a[:, 2:3] * n).astype(np.float32)
