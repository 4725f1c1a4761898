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
(benchmarks/bench_recover.py); the z-buffers of :func:`depth_view` follow the same switch. The kernels
implement the ``uniform`` specular model without shadow rays or pattern fit: for any other recovery
'auto' runs the numpy path, and an explicit ``"drjit"`` is refused (:func:`refuse_unimplemented`).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from ...core.errors import ConfigError
from ...core.structures import Mesh
from . import fused
from . import tangent as tan
from .normals import normalize
from .samples import Context, analyzer_axes, recover_samples
from .visibility import Occluder, led_visibility
from .texels import (DepthView, MergeConfig, TexelLayout, TexelSurface, UVMaps, _check_backend, dilate_rings,
                     project, texel_layout, texel_surface)
from .texels import depth_view as _depth_view


def use_fused(backend: str) -> bool:
    """Whether the compiled Dr.Jit path (:mod:`diffcap.recover.photometric.fused`) runs for a ``MergeConfig.backend``."""
    _check_backend(backend)
    if backend == "numpy":
        return False
    if backend == "drjit":
        fused.require()
        return True
    return fused.available()


def refuse_unimplemented(backend: str, recovery) -> None:
    """Raise :class:`~diffcap.core.errors.ConfigError` when ``backend`` is 'drjit' and the fused kernels do
    not implement ``recovery`` (a :class:`~diffcap.recover.photometric.samples.RecoveryConfig`; see
    :func:`diffcap.recover.photometric.fused.unimplemented`). 'auto' runs such a recovery on the numpy path."""
    missing = fused.unimplemented(recovery) if backend == "drjit" else []
    if missing:
        raise ConfigError(f'merge.backend = "drjit": the fused Dr.Jit kernels do not implement {"; ".join(missing)}; '
                          'set merge.backend = "auto" (runs it in numpy) or "numpy"')


def depth_view(camera, mesh: Mesh, cfg: MergeConfig, parts=None) -> DepthView:
    """:func:`diffcap.recover.photometric.texels.depth_view` with the z-buffer of ``cfg.backend``."""
    return _depth_view(camera, mesh, cfg, parts, fused.zbuffer if use_fused(cfg.backend) else None)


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


class TexelLeds:
    """LED visibility of the layout's texels (:mod:`visibility`), traced once per texel and kept (bool (M, L))."""

    def __init__(self, mesh: Mesh, surf: TexelSurface, ctx: Context):
        self.occluder = Occluder(mesh)
        self.surf, self.leds = surf, ctx.group_leds
        self.n0 = len(ctx.group_leds[0].pos)
        self.vis = np.zeros((len(surf.position), self.n0 + len(ctx.group_leds[1].pos)), bool)
        self.done = np.zeros(len(surf.position), bool)

    def trace(self, idx: np.ndarray, center: np.ndarray) -> None:
        """Trace the texels ``idx`` not traced yet (seen from a camera at ``center``: their normals are
        turned toward it for the rays' offset)."""
        idx = idx[~self.done[idx]]
        if idx.size:
            P, N = self.surf.position[idx], self.surf.normal[idx]
            N = N * np.where(np.einsum("mi,mi->m", N, center[None, :] - P) < 0, -1.0, 1.0).astype(np.float32)[:, None]
            vc, vp = led_visibility(self.occluder, self.leds, P, N)
            self.vis[idx, :self.n0], self.vis[idx, self.n0:] = vc > 0, vp > 0
            self.done[idx] = True

    def of(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(cross, parallel) float32 (m, L) visibility of traced texels ``idx``."""
        v = self.vis[idx]
        return v[:, :self.n0].astype(np.float32), v[:, self.n0:].astype(np.float32)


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
    refuse_unimplemented(cfg.backend, ctx.cfg)
    if use_fused(cfg.backend) and fused.implements(ctx.cfg):  # 'auto': the dome specular model and shadowing run in numpy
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
    leds = TexelLeds(mesh, surf, ctx) if ctx.cfg.shadowing else None
    for (cam, *stacks), dv in zip(views, depth_views):
        # a view is (camera, cross, parallel) or (camera, loader) with loader() -> (cross, parallel):
        # views are processed one at a time, so only one view's images are in memory
        cross, par = stacks if len(stacks) == 2 else stacks[0]()
        ana = ctx.cfg.diffuse_fresnel or ctx.cfg.specular_model == "dome"
        if leds is not None:  # shadow rays of the texels this view sees, before the (threaded) tiles
            leds.trace(np.flatnonzero(visibility_weights(cam, dv, surf, slice(0, M), cfg)[0] > 0),
                       cam.center.astype(np.float32))

        def tile(ab, cam=cam, dv=dv, cross=cross, par=par):
            wgt, xy, v = visibility_weights(cam, dv, surf, slice(*ab), cfg)
            on = wgt > 0
            if on.any():
                s = ab[0] + np.flatnonzero(on)
                w = wgt[on]
                rec = recover_samples(sample_stack(cross, xy[on]), sample_stack(par, xy[on]), v[on], surf.position[s],
                                      ctx, analyzer_axes(cam, v[on]) if ana else None,
                                      None if leds is None else leds.of(s))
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
        del cross, par, tile  # tile's defaults hold the stacks too: let go before the next view loads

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
