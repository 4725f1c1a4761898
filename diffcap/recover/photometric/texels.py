"""What the UV merge works on: its settings, the texel layout, the frame's surface at the texels,
the views' z-buffers and the merged maps. Shared by the numpy path (:mod:`.uvmerge`) and the
Dr.Jit one (:mod:`.fused`), so that neither imports the other.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ...core.structures import Mesh
from ...performer.geomap import uv_raster
from ...performer.raster import rasterize
from . import tangent as tan
from .normals import normalize


@dataclass(frozen=True)
class MergeConfig:
    """UV merge settings (``[merge]`` table of an eval preset)."""

    size: int = 512
    """UV map size S (S x S texels); the paper uses 4096"""
    parts: tuple[str, ...] = ("skin",)
    """mesh parts whose texels are recovered"""
    view_power: float = 2.0
    """exponent of the view-angle weight max(0, n.v) ** view_power"""
    min_cos: float = 0.15
    """texels seen more obliquely than acos(min_cos) are not used from that view"""
    edge_px: float = 8.0
    """silhouette/depth-edge distance (camera pixels) over which a view's weight ramps from 0 to 1"""
    edge_dz: float = 0.01
    """depth jump (metres) between neighbouring z-buffer pixels that counts as an occlusion edge"""
    depth_tol_px: float = 2.0
    """visibility tolerance, in pixel footprints (divided by the view-angle cosine)"""
    zbuffer_scale: float = 1.0
    """z-buffer resolution relative to the camera (e.g. 0.25 at 4K)"""
    tile_texels: int = 1 << 15
    """texels per tile (small enough that a tile's temporaries stay in the CPU cache)"""
    threads: int = 2
    """tiles processed in parallel (numpy and OpenCV release the GIL)"""
    dilate_px: int = 2
    """texels the merged maps are grown past the charts' borders"""
    backend: str = "auto"
    """'drjit' (compiled Dr.Jit LLVM kernels, :mod:`diffcap.recover.photometric.fused`; refused for a recovery they
    do not implement: the 'dome' specular models, shadowing, pattern_fit), 'numpy' (the tiled reference path), or
    'auto' (drjit where its LLVM backend runs and the kernels implement the recovery, else numpy)"""

    def __post_init__(self):
        _check_backend(self.backend)
        if not 16 <= self.size <= 16384:  # below 16 texels a face's charts are a few texels: no usable map
            raise ValueError(f"size must lie in 16..16384 texels, got {self.size}")
        if self.view_power < 0 or not 0.0 <= self.min_cos < 1.0:
            raise ValueError("view_power must be >= 0 and min_cos in [0, 1)")
        if self.tile_texels < 1 or self.threads < 1 or self.dilate_px < 0 or self.zbuffer_scale <= 0:
            raise ValueError("tile_texels and threads must be >= 1, dilate_px >= 0, zbuffer_scale > 0")
        if self.edge_px < 0 or self.edge_dz < 0 or self.depth_tol_px < 0:
            raise ValueError("edge_px, edge_dz and depth_tol_px must be >= 0")


@dataclass(frozen=True)
class TexelLayout:
    """The covered texels of an S x S UV map (row 0 = v = 1).

    Fields:
        size: S.
        index: int64 (M,) flat texel indices (row-major).
        face: int64 (M,) face index into the mesh per texel.
        bary: float32 (M, 3) barycentric weights of the face's corners.
    """

    size: int
    index: np.ndarray
    face: np.ndarray
    bary: np.ndarray


def texel_layout(mesh: Mesh, size: int, parts=("skin",)) -> TexelLayout:
    """Rasterize the mesh's UV layout once (topology only; reused for every frame)."""
    raster, sel = uv_raster(mesh, size, parts)
    tri = raster.tri.ravel()
    idx = np.nonzero(tri >= 0)[0]
    return TexelLayout(int(size), idx.astype(np.int64), sel[tri[idx]].astype(np.int64),
                       raster.bary.reshape(-1, 3)[idx].astype(np.float32))


@dataclass(frozen=True)
class TexelSurface:
    """The frame's surface at the covered texels: float32 (M, 3) position (metres), shading normal, dp/du."""

    position: np.ndarray
    normal: np.ndarray
    dpdu: np.ndarray


def texel_surface(mesh: Mesh, layout: TexelLayout) -> TexelSurface:
    """Interpolate positions and vertex normals; dp/du per face (Mitsuba's normal-map frame)."""
    F = mesh.faces[layout.face]
    b = layout.bary
    P = np.einsum("mk,mkc->mc", b, mesh.positions[F].astype(np.float32))
    N = normalize(np.einsum("mk,mkc->mc", b, mesh.vertex_normals()[F]))
    dpdu = tan.face_dpdu(mesh.positions, mesh.faces, mesh.uv, mesh.face_uv).astype(np.float32)[layout.face]
    return TexelSurface(P.astype(np.float32), N.astype(np.float32), dpdu)


@dataclass(frozen=True)
class DepthView:
    """A camera's z-buffer of the frame's geometry.

    Fields:
        z: float32 (h, w) camera z-depth, metres (inf where empty), at ``scale`` of the camera size.
        edge_dist: float32 (h, w) distance (camera pixels, full resolution) to the nearest
            silhouette or depth discontinuity.
        scale: z-buffer size / camera size.
    """

    z: np.ndarray
    edge_dist: np.ndarray
    scale: float


def _check_backend(backend: str) -> None:
    if backend not in ("auto", "drjit", "numpy"):
        raise ValueError(f"merge backend must be auto, drjit or numpy, got {backend!r}")


def project(camera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (M, 3) -> (pixel xy float32 (M, 2), camera z float32 (M,)).

    The pixel positions are rounded to float32 in whole-image coordinates and then shifted by the
    camera's ``origin`` (a crop's corner, :meth:`diffcap.stage.cameras.Camera.cropped`), which is
    exact for every point right of and below the corner: a crop's positions are the whole image's
    minus its corner bit for bit, so its bilinear samples (which take the fractional position at
    full float precision) are the whole image's too.
    """
    Xc = X.astype(np.float32) @ camera.R.T.astype(np.float32) + camera.t.astype(np.float32)
    z = Xc[:, 2]
    o = np.asarray(camera.origin, np.float64)
    K = camera.K.copy()
    K[:2, 2] = camera.whole_principal_point()
    if np.any(camera.dist != 0):
        xy = replace(camera, K=K, origin=(0, 0)).project(X)
    else:
        zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
        xy = np.stack([K[0, 0] * Xc[:, 0] / zs + K[0, 2], K[1, 1] * Xc[:, 1] / zs + K[1, 2]], -1)
    return xy.astype(np.float32) - o.astype(np.float32), z


def depth_view(camera, mesh: Mesh, cfg: MergeConfig, parts=None, zbuffer=None) -> DepthView:
    """Z-buffer the mesh (all parts unless ``parts``: occluders count) from ``camera``.

    ``zbuffer``: optional ``(xy (N, 2), z (N,), faces (F, 3), h, w) -> float32 (h, w)`` depth (inf
    where empty), e.g. :func:`diffcap.recover.photometric.fused.zbuffer`; default: the numpy rasterizer.
    """
    s = float(cfg.zbuffer_scale)
    h, w = max(1, int(round(camera.height * s))), max(1, int(round(camera.width * s)))
    m = mesh.submesh(parts) if parts else mesh
    xy, z = project(camera, m.positions)
    xy_s = (xy + 0.5) * np.array([w / camera.width, h / camera.height], np.float32) - 0.5
    F = m.faces
    front = (z[F] > 1e-3).all(1)
    F = F[front]
    if zbuffer is not None:
        zb = zbuffer(xy_s, z, F, h, w)
        cov = np.isfinite(zb)
    else:
        r = rasterize(xy_s[F], h, w, depth=-z[F])
        zb = np.full((h, w), np.inf, np.float32)
        cov = r.tri >= 0
        zf = np.einsum("hwk,hwk->hw", r.bary, z[F][np.maximum(r.tri, 0)]).astype(np.float32)
        zb[cov] = zf[cov]
    # occlusion edges: background, or a depth jump to a neighbour
    zz = np.where(cov, zb, 1e6).astype(np.float32)
    jump = np.zeros_like(cov)
    for dy, dx in ((0, 1), (1, 0)):
        a = zz[: h - dy, : w - dx]
        b = zz[dy:, dx:]
        j = np.abs(a - b) > cfg.edge_dz
        jump[: h - dy, : w - dx] |= j
        jump[dy:, dx:] |= j
    free = (cov & ~jump).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 3).astype(np.float32) / s
    return DepthView(zb, dist, s)


def dilate_rings(maps: dict, mask: np.ndarray, iterations: int, renormalize=()) -> np.ndarray:
    """Grow S x S maps past ``mask`` in place, ``iterations`` one-texel rings (mean of the valid 3x3 neighbours).

    The same result as :func:`diffcap.performer.raster.dilate` (zero border) per map, but only
    the ring texels are touched, so the cost is the charts' perimeter, not S x S x channels.
    ``maps``: name -> float32 (S, S, ...) C-contiguous arrays; ``mask``: bool (S, S). Maps named in
    ``renormalize`` get their grown texels normalized (vectors). Returns the grown mask.
    """
    S0, S1 = mask.shape
    m = mask.copy()
    flat = {k: a.reshape(S0 * S1, -1) for k, a in maps.items()}
    k3 = np.ones((3, 3), np.uint8)
    grown = []
    for _ in range(iterations):
        ring = (cv2.dilate(m.view(np.uint8), k3, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0) & ~m
        idx = np.flatnonzero(ring)
        if idx.size == 0:
            break
        y, x = np.divmod(idx, S1)
        mflat = m.ravel()
        cnt = np.zeros(idx.size, np.float32)
        sums = {k: np.zeros((idx.size, f.shape[1]), np.float32) for k, f in flat.items()}
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue  # the ring texel itself is not valid
                yy, xx = y + dy, x + dx
                nb = np.clip(yy, 0, S0 - 1) * S1 + np.clip(xx, 0, S1 - 1)
                ok = (yy >= 0) & (yy < S0) & (xx >= 0) & (xx < S1) & mflat[nb]
                cnt += ok
                for k, f in flat.items():
                    sums[k] += np.where(ok[:, None], f[nb], np.float32(0))
        for k, f in flat.items():
            f[idx] = sums[k] / cnt[:, None]
        mflat[idx] = True
        grown.append(idx)
    if grown and renormalize:  # after all rings, as the grown means of means are vectors too
        idx = np.concatenate(grown)
        for k in renormalize:
            flat[k][idx] = normalize(flat[k][idx])
    return m


@dataclass(frozen=True)
class UVMaps:
    """Merged maps of one frame (S x S, row 0 = v = 1); zero where ``weight`` is 0.

    Fields:
        albedo: float32 (S, S, 3) diffuse albedo rho_d, linear RGB.
        specular: float32 (S, S) specular intensity rho_s.
        normal: float32 (S, S, 3) object(world)-space output normal.
        normal_tangent: float32 (S, S, 3) tangent-space normal (Mitsuba normalmap / OpenGL Y+).
        normal_specular: float32 (S, S, 3) world specular normal (zero where no view trusted it).
        normal_diffuse: float32 (S, S, 3, 3) world diffuse normal per colour channel (R, G, B).
        weight: float32 (S, S) sum of the views' weights; views: uint32 (S, S) contributing views.
        spec_weight: float32 (S, S) sum of the views' weights times their specular confidence.
    """

    albedo: np.ndarray
    specular: np.ndarray
    normal: np.ndarray
    normal_tangent: np.ndarray
    normal_specular: np.ndarray
    normal_diffuse: np.ndarray
    weight: np.ndarray
    views: np.ndarray
    spec_weight: np.ndarray
