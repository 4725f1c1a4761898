"""Geometry maps (the paper's representation): UV position maps and their inverse.

A geometry map of size S holds at texel (i, j) the 3D position of the surface at that texel's
UV (docs/NOTATION.md: row 0 is v = v1 of ``uv_box``). Texels no triangle covers are invalid;
the map is grown by ``pad`` texels past the charts' borders (so bilinear sampling at a border
vertex stays on the surface) and zero beyond. :func:`sample_vertices` is the inverse: it
bilinearly samples the map at each vertex's UV (averaged over the vertex's face corners).
"""
from __future__ import annotations

import functools
import hashlib

import numpy as np

from ..core.structures import Mesh
from .raster import Raster, dilate, rasterize_uv, uv_to_pixel

DEFAULT_BOX = (0.0, 0.0, 1.0, 1.0)


def _faces_of(mesh: Mesh, parts) -> np.ndarray:
    if not parts:
        return np.arange(len(mesh.faces))
    missing = [p for p in parts if p not in mesh.parts]
    if missing:
        raise KeyError(f"mesh has no part(s) {missing}; parts are {sorted(mesh.parts)}")
    return np.unique(np.concatenate([mesh.parts[p] for p in parts]))


@functools.lru_cache(maxsize=16)
def _raster_cached(key: str, uv_bytes: bytes, fuv_bytes: bytes, n_uv: int, size: int, box) -> Raster:
    uv = np.frombuffer(uv_bytes, np.float32).reshape(n_uv, 2)
    fuv = np.frombuffer(fuv_bytes, np.int32).reshape(-1, 3)
    return rasterize_uv(uv, fuv, size, size, box)


def uv_raster(mesh: Mesh, size: int, parts=("skin",), uv_box=DEFAULT_BOX) -> tuple[Raster, np.ndarray]:
    """The (cached) UV rasterization of the mesh's ``parts``: (Raster, face ids (F',) it indexes)."""
    sel = _faces_of(mesh, parts)
    uvb = np.ascontiguousarray(mesh.uv, np.float32).tobytes()
    fb = np.ascontiguousarray(mesh.face_uv[sel], np.int32).tobytes()
    key = hashlib.sha1(uvb + fb).hexdigest()
    return _raster_cached(key, uvb, fb, int(mesh.uv.shape[0]), int(size), tuple(float(x) for x in uv_box)), sel


def geometry_map(mesh: Mesh, size: int = 256, parts=("skin",), uv_box=DEFAULT_BOX, pad: int = 2,
                 return_mask: bool = False):
    """Rasterize vertex positions into UV space.

    Args:
        mesh: the mesh (positions float32 (N, 3), any frame; the map stores them as given).
        size: S, the map is (S, S).
        parts: mesh parts to include (default the skin).
        uv_box: (u0, v0, u1, v1) region of UV space the map covers (e.g. ``FACE_UV_BOX``).
        pad: texels the charts are grown by (0: no growth).
        return_mask: also return the validity mask.

    Returns:
        float32 (S, S, 3) positions (zero where invalid), and with ``return_mask`` a bool
        (S, S) mask of texels a triangle covers (before padding).
    """
    r, sel = uv_raster(mesh, size, parts, uv_box)
    corner = mesh.positions[mesh.faces[sel]]  # (F', 3, 3)
    g = r.interpolate(corner)
    mask = r.mask
    if pad > 0:
        g, grown = dilate(g, mask, pad)
        g[~grown] = 0
    return (g, mask) if return_mask else g


def sample_map(img: np.ndarray, uv: np.ndarray, uv_box=DEFAULT_BOX) -> np.ndarray:
    """Bilinear samples of an (H, W, C) map at UVs (P, 2) -> float32 (P, C) (edge-clamped)."""
    H, W = img.shape[:2]
    xy = uv_to_pixel(np.asarray(uv, np.float64), H, W, uv_box)
    x = np.clip(xy[:, 0], 0, W - 1)
    y = np.clip(xy[:, 1], 0, H - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 2)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    im = img.reshape(H, W, -1).astype(np.float32)
    out = (im[y0, x0] * (1 - fx) * (1 - fy) + im[y0, x0 + 1] * fx * (1 - fy)
           + im[y0 + 1, x0] * (1 - fx) * fy + im[y0 + 1, x0 + 1] * fx * fy)
    return out.astype(np.float32)


def sample_map_masked(img: np.ndarray, mask: np.ndarray, uv: np.ndarray, uv_box=DEFAULT_BOX) -> np.ndarray:
    """Samples of an (H, W, C) map at UVs (P, 2) that only trust ``mask`` texels.

    Where the 4 bilinear texels are valid this is bilinear interpolation; elsewhere (chart
    borders) a plane fitted to the valid texels of the 4 x 4 neighbourhood (tent-weighted least
    squares) is evaluated, so maps that are linear in UV are reproduced exactly up to the border.
    """
    H, W = img.shape[:2]
    im = img.reshape(H, W, -1).astype(np.float64)
    out = sample_map(img, uv, uv_box).astype(np.float64)
    xy = uv_to_pixel(np.asarray(uv, np.float64), H, W, uv_box)
    x0 = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, W - 2)
    y0 = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, H - 2)
    ok4 = mask[y0, x0] & mask[y0, x0 + 1] & mask[y0 + 1, x0] & mask[y0 + 1, x0 + 1]
    bad = np.nonzero(~ok4)[0]
    if bad.size:
        off = np.arange(-1, 3)
        xs = np.clip(x0[bad, None, None] + off[None, None, :], 0, W - 1)
        ys = np.clip(y0[bad, None, None] + off[None, :, None], 0, H - 1)
        xs, ys = np.broadcast_to(xs, (bad.size, 4, 4)).reshape(bad.size, 16), np.broadcast_to(ys, (bad.size, 4, 4)).reshape(bad.size, 16)
        dx = xs - xy[bad, 0:1]
        dy = ys - xy[bad, 1:2]
        w = np.clip(1 - np.abs(dx) / 2.5, 0, None) * np.clip(1 - np.abs(dy) / 2.5, 0, None) * mask[ys, xs]
        A = np.stack([np.ones_like(dx), dx, dy], -1)                     # (P, 16, 3)
        AtA = np.einsum("pk,pki,pkj->pij", w, A, A) + 1e-9 * np.eye(3)
        Atb = np.einsum("pk,pki,pkc->pic", w, A, im[ys, xs])
        nvalid = (w > 0).sum(1)
        fit = nvalid >= 3
        cond_ok = np.abs(np.linalg.det(AtA)) > 1e-6
        use = fit & cond_ok
        sol = np.linalg.solve(AtA[use], Atb[use])                        # (P', 3, C)
        out[bad[use]] = sol[:, 0, :]
        # too few valid texels: weighted mean of what is valid (or leave the bilinear sample)
        rest = ~use & (nvalid > 0)
        if rest.any():
            ws = w[rest] / w[rest].sum(1, keepdims=True)
            out[bad[rest]] = np.einsum("pk,pkc->pc", ws, im[ys[rest], xs[rest]])
    return out.astype(np.float32)


def sample_vertices(gmap: np.ndarray, mesh: Mesh, parts=("skin",), uv_box=DEFAULT_BOX,
                    mask: np.ndarray | None = None) -> np.ndarray:
    """The inverse of :func:`geometry_map`: positions back onto vertices by UV sampling.

    Args:
        gmap: float32 (S, S, 3) geometry map.
        mesh: supplies UVs/topology; vertices outside ``parts`` keep ``mesh.positions``.
        mask: bool (S, S) texels that hold surface values (default: the texels the mesh's UV
            charts cover, as :func:`geometry_map` returns with ``return_mask``).

    Returns:
        float32 (N, 3): for each vertex of ``parts`` the mean over its face corners' UVs of
        :func:`sample_map_masked`.
    """
    sel = _faces_of(mesh, parts)
    if mask is None:
        mask = uv_raster(mesh, gmap.shape[0], parts, uv_box)[0].mask
    v = mesh.faces[sel].ravel()
    t = mesh.face_uv[sel].ravel()
    pairs = np.unique(np.stack([v, t], 1), axis=0)
    s = sample_map_masked(gmap, mask, mesh.uv[pairs[:, 1]], uv_box)
    out = mesh.positions.astype(np.float64).copy()
    acc = np.zeros_like(out)
    cnt = np.zeros(len(out))
    np.add.at(acc, pairs[:, 0], s)
    np.add.at(cnt, pairs[:, 0], 1)
    has = cnt > 0
    out[has] = acc[has] / cnt[has, None]
    return out.astype(np.float32)


def round_trip_error(mesh: Mesh, size: int = 256, parts=("skin",), uv_box=DEFAULT_BOX) -> np.ndarray:
    """Per-vertex |sample_vertices(geometry_map(mesh)) - positions| float32 (N',) metres, over ``parts``."""
    g = geometry_map(mesh, size, parts, uv_box)
    back = sample_vertices(g, mesh, parts, uv_box)
    vid = np.unique(mesh.faces[_faces_of(mesh, parts)])
    return np.linalg.norm(back[vid] - mesh.positions[vid], axis=1).astype(np.float32)
