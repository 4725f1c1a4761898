"""A vectorized numpy triangle rasterizer (UV space and simple orthographic previews).

Pixel coordinates: (x, y) = (column, row); pixel (i, j) has its centre at (x=j, y=i). A pixel
belongs to a triangle when its centre lies inside or on the edge (barycentric >= -1e-7); where
triangles share a pixel the first one (lowest index) wins, or the nearest when depth is given.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK = 1 << 22  # candidate pixels per batch (bounds memory at 4K)


@dataclass(frozen=True)
class Raster:
    """Result of :func:`rasterize`.

    Fields:
        tri: int32 (H, W), triangle index per pixel, -1 where empty.
        bary: float32 (H, W, 3), barycentric weights of the triangle's corners (0 where empty).
    """

    tri: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """bool (H, W): covered pixels."""
        return self.tri >= 0

    def interpolate(self, corner_values: np.ndarray) -> np.ndarray:
        """Interpolate per-corner values float (F, 3, C) -> float32 (H, W, C) (0 where empty)."""
        H, W = self.tri.shape
        C = corner_values.shape[-1]
        out = np.zeros((H * W, C), np.float32)
        m = self.tri.ravel() >= 0
        t = self.tri.ravel()[m]
        b = self.bary.reshape(-1, 3)[m]
        out[m] = np.einsum("pk,pkc->pc", b, corner_values[t].astype(np.float32))
        return out.reshape(H, W, C)


def _candidates(xy: np.ndarray, H: int, W: int):
    x0 = np.clip(np.ceil(xy[:, :, 0].min(1) - 1e-9), 0, W - 1).astype(np.int64)
    x1 = np.clip(np.floor(xy[:, :, 0].max(1) + 1e-9), 0, W - 1).astype(np.int64)
    y0 = np.clip(np.ceil(xy[:, :, 1].min(1) - 1e-9), 0, H - 1).astype(np.int64)
    y1 = np.clip(np.floor(xy[:, :, 1].max(1) + 1e-9), 0, H - 1).astype(np.int64)
    bw = np.maximum(x1 - x0 + 1, 0)
    bh = np.maximum(y1 - y0 + 1, 0)
    inside_img = (xy[:, :, 0].max(1) >= 0) & (xy[:, :, 0].min(1) <= W - 1) & (xy[:, :, 1].max(1) >= 0) & (xy[:, :, 1].min(1) <= H - 1)
    n = np.where(inside_img, bw * bh, 0)
    return x0, y0, bw, n


def _pixel_chunks(xy: np.ndarray, H: int, W: int):
    """Yield, chunk by chunk (~_CHUNK candidates), every (triangle, pixel centre) pair of the
    triangles' bounding boxes: (t, px, py, lam, ok) with barycentrics lam float64 (P, 3) and
    ok False for degenerate triangles."""
    x0, y0, bw, n = _candidates(xy, H, W)
    csum = np.cumsum(n)
    start = 0
    while start < len(xy):
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + _CHUNK, side="right")), start + 1)
        ids = np.arange(start, stop)
        cnt = n[ids]
        ids, cnt = ids[cnt > 0], cnt[cnt > 0]
        start = stop
        if ids.size == 0:
            continue
        t = np.repeat(ids, cnt)
        offs = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        px = x0[t] + offs % bw[t]
        py = y0[t] + offs // bw[t]
        a, b, c = xy[t, 0], xy[t, 1], xy[t, 2]
        v0x, v0y = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        v1x, v1y = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
        den = v0x * v1y - v1x * v0y
        ok = np.abs(den) > 1e-14
        den = np.where(ok, den, 1.0)
        qx, qy = px - a[:, 0], py - a[:, 1]
        l1 = (qx * v1y - v1x * qy) / den
        l2 = (v0x * qy - qx * v0y) / den
        yield t, px, py, np.stack([1.0 - l1 - l2, l1, l2], 1), ok


def rasterize(xy: np.ndarray, H: int, W: int, depth: np.ndarray | None = None) -> Raster:
    """Rasterize triangles given in pixel coordinates.

    Args:
        xy: float (F, 3, 2) corner positions (x = column, y = row; pixel centres at integers).
        H, W: image size.
        depth: optional float (F, 3) per-corner depth; the *largest* interpolated value wins
            (a camera looking down -z sees the largest z first).

    Returns:
        Raster with triangle ids and barycentrics.
    """
    xy = np.asarray(xy, np.float64)
    tri = np.full(H * W, -1, np.int64)
    bary = np.zeros((H * W, 3), np.float32)
    zbuf = np.full(H * W, -np.inf) if depth is not None else None
    for t, px, py, lam, ok in _pixel_chunks(xy, H, W):
        inside = ok & (lam >= -1e-7).all(1)
        pix = (py * W + px)[inside]
        t = t[inside]
        lam = lam[inside]
        if depth is None:
            # first (lowest triangle index) wins: keep first occurrence, and only empty pixels
            uniq, first = np.unique(pix, return_index=True)
            free = tri[uniq] < 0
            sel = first[free]
        else:
            z = np.einsum("pk,pk->p", lam, np.asarray(depth, np.float64)[t])
            order = np.lexsort((-z, pix))
            pix_s = pix[order]
            keep = np.ones(len(order), bool)
            keep[1:] = pix_s[1:] != pix_s[:-1]
            sel = order[keep]
            sel = sel[z[sel] > zbuf[pix[sel]]]
            zbuf[pix[sel]] = z[sel]
        tri[pix[sel]] = t[sel]
        bary[pix[sel]] = np.clip(lam[sel], 0.0, 1.0)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    bary[tri < 0] = 0
    return Raster(tri.reshape(H, W).astype(np.int32), bary.reshape(H, W, 3))


def uv_to_pixel(uv: np.ndarray, H: int, W: int, uv_box=(0.0, 0.0, 1.0, 1.0)) -> np.ndarray:
    """UV (..., 2), OBJ convention, inside ``uv_box`` (u0, v0, u1, v1) -> pixel (x, y) of an (H, W) image.

    Texel (i, j) centre is u = u0 + (j + 0.5)/W (u1 - u0), v = v1 - (i + 0.5)/H (v1 - v0)
    (docs/NOTATION.md: row 0 is the top, v = v1).
    """
    u0, v0, u1, v1 = uv_box
    x = (uv[..., 0] - u0) / (u1 - u0) * W - 0.5
    y = (v1 - uv[..., 1]) / (v1 - v0) * H - 0.5
    return np.stack([x, y], -1)


def rasterize_uv(uv: np.ndarray, face_uv: np.ndarray, H: int, W: int, uv_box=(0.0, 0.0, 1.0, 1.0)) -> Raster:
    """Rasterize a mesh's UV layout: uv float (T, 2), face_uv int (F, 3) -> Raster (H, W)."""
    return rasterize(uv_to_pixel(np.asarray(uv, np.float64)[face_uv], H, W, uv_box), H, W)


def dilate(values: np.ndarray, mask: np.ndarray, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Grow valid texels into their empty neighbours (mean of the valid 3x3 neighbours).

    values: float32 (H, W, C); mask: bool (H, W). Returns the grown (values, mask).
    """
    import cv2

    v = values.astype(np.float32).copy()
    m = mask.astype(np.float32)
    for _ in range(iterations):
        s = cv2.boxFilter(v * m[..., None], -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        c = cv2.boxFilter(m, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        if s.ndim == 2:
            s = s[..., None]
        grow = (m == 0) & (c > 0)
        v[grow] = s[grow] / c[grow][:, None]
        m = np.where(grow, 1.0, m).astype(np.float32)
    return v, m > 0


def coverage_count(xy: np.ndarray, H: int, W: int, eps: float = 1e-6) -> np.ndarray:
    """int32 (H, W): how many triangles (pixel coordinates, (F, 3, 2)) contain each pixel centre
    strictly inside (barycentric > eps). More than 1 anywhere means overlapping triangles."""
    xy = np.asarray(xy, np.float64)
    count = np.zeros(H * W, np.int64)
    for _, px, py, lam, ok in _pixel_chunks(xy, H, W):
        inside = ok & (lam > eps).all(1)
        count += np.bincount((py * W + px)[inside], minlength=H * W)
    return count.reshape(H, W).astype(np.int32)
