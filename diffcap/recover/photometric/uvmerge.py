"""UV-space recovery and merge across the high-speed views (Ghosh et al. 2011).

For every texel of the mesh's UV layout the surface point p, its interpolated (shading) normal
and dp/du come from the frame's geometry (ground truth or recovered). Each view then

1. projects p with its calibration (``Camera``: OpenCV K, R, t, distortion via cv2 when non-zero);
2. tests visibility against a z-buffer of the same geometry seen from that camera
   (``performer.raster.rasterize`` with depth; at ``zbuffer_scale`` of the camera resolution);
3. weights the texel by the view angle, ``max(0, n_s . v) ** view_power``, and by the distance
   to the nearest silhouette or depth discontinuity in the z-buffer, ``smoothstep(d / edge_px)``;
4. samples the 7 cross and 7 parallel pattern images bilinearly at the projection and runs
   :func:`diffcap.recover.photometric.samples.recover_samples` with the texel's exact p and view direction.

The views' estimates are blended with those weights (normals: weighted vector sum, then
normalized; specular normals additionally by their confidence). Texels are processed in tiles
(``tile_texels``), so memory is bounded by the accumulators (22 floats per texel) plus one tile.

That is the numpy reference path (``backend = "numpy"``). By default (``"auto"``) the same math
runs as compiled Dr.Jit kernels, :mod:`diffcap.recover.photometric.fused`, about 4x faster at 4096^2
(benchmarks/bench_recover.py); the z-buffers of :func:`depth_view` follow the same switch.
"""
from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ...core.structures import Mesh
from ...performer.geomap import uv_raster
from ...performer.raster import rasterize
from . import tangent as tan
from .samples import Context, analyzer_axes, recover_samples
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
    """'drjit' (compiled Dr.Jit LLVM kernels, :mod:`diffcap.recover.photometric.fused`), 'numpy' (the tiled reference
    path), or 'auto' (drjit where its LLVM backend runs)"""

    def __post_init__(self):
        _check_backend(self.backend)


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


def use_fused(backend: str) -> bool:
    """Whether the compiled Dr.Jit path (:mod:`diffcap.recover.photometric.fused`) runs for a ``MergeConfig.backend``."""
    _check_backend(backend)
    if backend == "numpy":
        return False
    from . import fused

    if backend == "drjit":
        fused.require()
        return True
    return fused.available()


def project(camera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (M, 3) -> (pixel xy float32 (M, 2), camera z float32 (M,))."""
    Xc = X.astype(np.float32) @ camera.R.T.astype(np.float32) + camera.t.astype(np.float32)
    z = Xc[:, 2]
    if np.any(camera.dist != 0):
        xy = camera.project(X).astype(np.float32)
    else:
        K = camera.K
        zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
        xy = np.stack([K[0, 0] * Xc[:, 0] / zs + K[0, 2], K[1, 1] * Xc[:, 1] / zs + K[1, 2]], -1).astype(np.float32)
    return xy, z


def depth_view(camera, mesh: Mesh, cfg: MergeConfig, parts=None) -> DepthView:
    """Z-buffer the mesh (all parts unless ``parts``: occluders count) from ``camera``."""
    s = float(cfg.zbuffer_scale)
    h, w = max(1, int(round(camera.height * s))), max(1, int(round(camera.width * s)))
    m = mesh.submesh(parts) if parts else mesh
    xy, z = project(camera, m.positions)
    xy_s = (xy + 0.5) * np.array([w / camera.width, h / camera.height], np.float32) - 0.5
    F = m.faces
    front = (z[F] > 1e-3).all(1)
    F = F[front]
    if use_fused(cfg.backend):
        from . import fused

        zb = fused.zbuffer(xy_s, z, F, h, w)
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


def visibility_weights(camera, dv: DepthView, surf: TexelSurface, sel: np.ndarray, cfg: MergeConfig
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(weight (m,), pixel xy (m, 2), view dirs (m, 3)) for texels ``sel`` (indices or a slice) of one tile."""
    P = surf.position[sel]
    xy, z = project(camera, P)
    v = normalize(camera.center.astype(np.float32)[None, :] - P)
    cos = np.einsum("mi,mi->m", surf.normal[sel], v)
    h, w = dv.z.shape
    xs = np.clip(np.round((xy[:, 0] + 0.5) * dv.scale - 0.5), 0, w - 1).astype(np.int64)
    ys = np.clip(np.round((xy[:, 1] + 0.5) * dv.scale - 0.5), 0, h - 1).astype(np.int64)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= camera.width - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= camera.height - 1)
    footprint = z / (camera.K[0, 0] * dv.scale)
    tol = cfg.depth_tol_px * footprint / np.maximum(cos, 0.2)
    zb = dv.z[ys, xs]
    vis = inside & (z > 0) & (z <= zb + tol) & (cos > cfg.min_cos)
    ed = dv.edge_dist[ys, xs]
    t = np.clip(ed / max(cfg.edge_px, 1e-6), 0, 1)
    wgt = np.where(vis, np.maximum(cos, 0) ** cfg.view_power * t * t * (3 - 2 * t), 0.0).astype(np.float32)
    return wgt, xy, v


def sample_stack(stack: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (7, H, W, 3) stack at pixel positions (m, 2) -> float32 (7, m, 3)."""
    m = xy.shape[0]
    cols = 1024
    rows = max(1, (m + cols - 1) // cols)
    mxy = np.zeros((rows * cols, 2), np.float32)  # one 2-channel map; the padding samples are dropped
    mxy[:m] = xy
    mxy = mxy.reshape(rows, cols, 2)
    C = stack.shape[-1]
    out = np.empty((stack.shape[0], rows * cols, C), np.float32)
    for k in range(stack.shape[0]):
        dst = out[k].reshape(rows, cols, C)
        r = cv2.remap(stack[k], mxy, None, cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_REPLICATE)
        if r is not dst and not np.shares_memory(r, dst):  # OpenCV allocated its own output
            dst[...] = r
    return out[:, :m]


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


def merge_uv(views, mesh: Mesh, layout: TexelLayout, ctx: Context, cfg: MergeConfig = MergeConfig(),
             depth_views=None, progress=None) -> UVMaps:
    """Recover and merge one frame in UV space.

    Args:
        views: sequence of ``(camera, cross, parallel)`` with stacks float32 (7, H, W, 3), or of
            ``(camera, loader)`` with ``loader() -> (cross, parallel)`` (one view in memory at a time).
        mesh: the frame's geometry (world frame), same topology/UVs as ``layout``.
        layout: :func:`texel_layout` of the mesh.
        ctx: recovery context (dome tables, config).
        depth_views: optional precomputed :class:`DepthView` per view.
        progress: optional callable(n_texels_done) for a progress bar.
    """
    if use_fused(cfg.backend):
        from . import fused

        return fused.merge(views, mesh, layout, ctx, cfg, depth_views, progress)
    S = layout.size
    surf = texel_surface(mesh, layout)
    if depth_views is None:
        depth_views = [depth_view(v[0], mesh, cfg) for v in views]
    M = len(layout.index)
    # one (M, 22) accumulator, so each tile adds its rows with a single scatter; columns:
    # 0 weight, 1-3 albedo, 4 specular, 5-7 normal, 8-10 specular normal (x confidence), 11-19 diffuse
    # normals, 20 weight x confidence, 21 number of views (exact in float32)
    A = np.zeros((M, 22), np.float32)

    bounds = [(a, min(M, a + cfg.tile_texels)) for a in range(0, M, cfg.tile_texels)]
    for (cam, *stacks), dv in zip(views, depth_views):
        # a view is (camera, cross, parallel) or (camera, loader) with loader() -> (cross, parallel):
        # views are processed one at a time, so only one view's images are in memory
        cross, par = stacks if len(stacks) == 2 else stacks[0]()
        ana = ctx.cfg.diffuse_fresnel

        def tile(ab, cam=cam, dv=dv, cross=cross, par=par):
            wgt, xy, v = visibility_weights(cam, dv, surf, slice(*ab), cfg)
            on = wgt > 0
            if on.any():
                s = ab[0] + np.flatnonzero(on)
                w = wgt[on]
                rec = recover_samples(sample_stack(cross, xy[on]), sample_stack(par, xy[on]), v[on], surf.position[s],
                                      ctx, analyzer_axes(cam, v[on]) if ana else None)
                blk = np.empty((len(s), 22), np.float32)
                wc = w * rec.spec_conf
                blk[:, 0] = w
                np.multiply(w[:, None], rec.albedo, out=blk[:, 1:4])
                np.multiply(w, rec.specular, out=blk[:, 4])
                np.multiply(w[:, None], rec.normal, out=blk[:, 5:8])
                np.multiply(wc[:, None], rec.normal_specular, out=blk[:, 8:11])
                np.multiply(w[:, None], rec.normal_diffuse.reshape(-1, 9), out=blk[:, 11:20])
                blk[:, 20] = wc
                blk[:, 21] = 1
                A[s] += blk
            if progress is not None:
                progress(ab[1] - ab[0])

        if cfg.threads > 1 and len(bounds) > 1:
            with ThreadPoolExecutor(cfg.threads) as ex:
                list(ex.map(tile, bounds))
        else:
            for ab in bounds:
                tile(ab)
        del cross, par

    # everything below on the recovered texels only (elsewhere every map is 0)
    keep = np.flatnonzero(A[:, 0] > 0)
    pix = layout.index[keep]
    Ak = A[keep]
    w = Ak[:, 0]
    inv = (1.0 / np.maximum(w, 1e-30)).astype(np.float32)
    n = normalize(Ak[:, 5:8])
    nt = tan.bake(n, surf.normal[keep], surf.dpdu[keep])

    def to_map(vals):
        out = np.zeros((S * S,) + vals.shape[1:], np.float32)
        out[pix] = vals
        return out.reshape((S, S) + vals.shape[1:])

    mask = np.zeros(S * S, bool)
    mask[pix] = True
    mask = mask.reshape(S, S)
    maps = {"albedo": to_map(Ak[:, 1:4] * inv[:, None]), "specular": to_map(Ak[:, 4] * inv),
            "normal": to_map(n), "normal_tangent": to_map(nt), "normal_specular": to_map(normalize(Ak[:, 8:11])),
            "normal_diffuse": to_map(normalize(Ak[:, 11:20].reshape(-1, 3, 3)).reshape(-1, 9)).reshape(S, S, 3, 3)}
    if cfg.dilate_px > 0:
        dilate_rings(maps, mask, cfg.dilate_px, renormalize=("normal", "normal_tangent", "normal_specular"))
    views_map = np.zeros(S * S, np.uint32)
    views_map[pix] = Ak[:, 21].astype(np.uint32)
    return UVMaps(weight=to_map(w), views=views_map.reshape(S, S), spec_weight=to_map(Ak[:, 20]), **maps)
