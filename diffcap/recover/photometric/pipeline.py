"""The photometric pipeline: a capture folder -> per-frame UV maps (and per-camera image maps).

Reads only what a real stage records (:class:`diffcap.capture.layout.CaptureFolder`):
``calibration.yml``, ``schedule.json``, ``dome.toml`` and the ``rgb`` layer of
``frames/fNNNN/hs/<camera>/<subframe>.exr``, plus the frame's geometry: the meshes ``diffcap recover
geometry`` fitted (``--geometry DIR``; topology and UVs from the face template they were fitted
with, or ``--template``). Ground-truth geometry only through the explicit switch ``--geometry
truth`` (:class:`diffcap.capture.truth.TruthGeometry`); the run's manifest then starts with
:data:`diffcap.capture.truth.TRUTH_GEOMETRY_NOTE`. The ``layer`` option reads rendered truth when it is
not ``rgb``: only ``diffcap validate`` passes such a capture reader.

Output (``diffcap recover photometric CAPTURE --geometry DIR --out OUT``; files:
:mod:`diffcap.recover.mapfiles`)::

    OUT/config.toml, manifest.json      the run folder (resolved config, versions, checksums)
    OUT/frames/fNNNN/maps.exr           merged UV maps (layers in diffcap.recover.mapfiles)
    OUT/frames/fNNNN/views/<cam>.exr    image-space estimates of each high-speed camera
    OUT/previews/fNNNN.png              albedo | specular | object normal | tangent normal
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...capture.layout import RECORDED, CaptureFolder
from ...core.errors import ConfigError, InputError
from ...core.frames import frame_dir, frame_name
from ...core.preview import colormap8, contact_sheet, linear_to_srgb8, normals_to_rgb8, write_png
from .. import mapfiles
from . import flow as flw
from . import fused
from .samples import Context, RecoveryConfig, analyzer_axes, recover_samples
from .uvmerge import MergeConfig, UVMaps, depth_view, merge_uv, refuse_unimplemented, texel_layout, use_fused


@dataclass(frozen=True)
class FlowConfig:
    """Subframe alignment (``[flow]`` table)."""

    method: str = "none"
    """'none', 'dis', 'deepflow' or 'tvl1' (diffcap.recover.photometric.flow)"""
    scale: float = 1.0
    """flow computed on the tracking images resized by this factor, then upsampled (0.25 at 4K)"""

    def __post_init__(self):
        if not 0 < self.scale <= 1:
            raise ValueError(f"flow.scale must be in (0, 1], got {self.scale}")


@dataclass(frozen=True)
class PhotometricConfig:
    """A photometric recovery run (an ``eval/photometric_*.toml`` preset)."""

    description: str = ""
    """one line saying what the preset is for"""
    layer: str = RECORDED
    """image layer of the subframe EXRs: 'rgb' (what the camera recorded); 'radiance' (noise-free,
    rendered truth) only in validation (``diffcap validate``), never ``recover photometric``"""
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    """the per-sample math"""
    merge: MergeConfig = field(default_factory=MergeConfig)
    """the UV merge"""
    flow: FlowConfig = field(default_factory=FlowConfig)
    """subframe alignment"""
    image_maps: bool = True
    """also write the per-camera image-space estimates (needed by ``diffcap validate``)"""
    crop: bool = field(default=True, metadata={"absent": False})  # before it existed: whole images
    """each camera's stacks, image maps and merge cover only the frame mesh's bounding box in its image
    (:func:`face_window`), not the whole sensor: the same values (pixel positions are rounded in
    whole-image pixels, ``Camera.origin``; bit for bit where the window's corners fall on the merge's
    z-buffer grid, :data:`WINDOW_ALIGN`) at a fraction of the memory and time (docs/SCALE.md).
    The subframes are still read whole, and the flow runs on whole images. False: whole images"""
    compression: str = "zip"
    """EXR compression of the written maps (``maps.exr``, ``views/<cam>.exr``), all lossless: 'zip'
    (smallest), 'rle' (far less CPU to write, larger files), 'none' (diffcap.core.exr.COMPRESSION)"""

    def __post_init__(self):
        from ...core.exr import COMPRESSION

        if self.compression not in COMPRESSION:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSION)}, got {self.compression!r}")
        refuse_unimplemented(self.merge.backend, self.recovery)  # before any output is written


# ----------------------------------------------------------------------------- geometry
def load_template(spec: str | os.PathLike | None = None):
    """The face template (topology, UVs, parts) recovery maps onto: the neutral mesh of a face model
    folder (ICT-FaceKit layout), ``"builtin"``, or None for the default model
    (:func:`diffcap.performer.facemodel.resolve_model_path`)."""
    from ...performer.facemodel import load_face_model

    return load_face_model(str(spec) if spec else None).neutral_mesh()


def load_geometry(f: int, geometry, template):
    """Frame f's mesh: the template with the positions ``recover geometry`` fitted (``geometry`` is
    its output folder: ``fNNNN.npz``, or a ``fNNNN.ply`` / ``frames/fNNNN/mesh.ply`` in template
    vertex order), or ``geometry(f)`` if ``geometry`` is callable (e.g.
    :class:`diffcap.capture.truth.TruthGeometry`, ``--geometry truth``).
    """
    if callable(geometry):
        return geometry(f)
    g = Path(geometry)
    name = frame_name(f)
    cands = [g / f"{name}.npz", g / f"{name}.ply", frame_dir(g, f) / "mesh.ply"]
    for p in cands:
        if p.is_file():
            if p.suffix == ".npz":
                pos = np.load(p)["positions"]
            else:
                import trimesh

                tm = trimesh.load(p, process=False)
                pos = np.asarray(tm.vertices)
                vid = getattr(tm, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data", None)
                if vid is not None and "vid" in vid.dtype.names:
                    full = np.zeros_like(template.positions)
                    full[np.asarray(vid["vid"], np.int64)] = pos
                    pos = full
            if pos.shape != template.positions.shape:
                raise InputError(f"{p}: {pos.shape[0]} vertices, the template has {template.positions.shape[0]} "
                                 f"(name the template the geometry was fitted with: --template)")
            return template.with_positions(np.asarray(pos, np.float32))
    raise InputError(f"{g}: no geometry for frame {f} (looked for {', '.join(c.name for c in cands)})")


# ----------------------------------------------------------------------------- recovery


def _prefetched(fn, items, depth: int = 2):
    """``fn(item)`` for each item, in order, with up to ``depth`` calls running ahead on threads
    (EXR decoding and cv2 release the GIL: reading 4K subframes two at a time is about 3x faster
    here). At most ``depth`` + 1 results exist at once."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    items = list(items)
    with ThreadPoolExecutor(max(1, depth)) as ex:
        pending = deque(ex.submit(fn, it) for it in items[:depth])
        for i in range(len(items)):
            if i + depth < len(items):
                pending.append(ex.submit(fn, items[i + depth]))
            yield pending.popleft().result()


WINDOW_ALIGN = 16
"""pixel multiple of a :func:`face_window`'s corners (where the image size allows): the merge's
z-buffer at 1/2 .. 1/16 of the camera size then falls on the same pixels as for the whole image"""


def face_window(camera, mesh, zbuffer_scale: float = 1.0) -> tuple[int, int, int, int]:
    """(x0, y0, w, h): the pixels of ``camera`` that recovery needs for ``mesh``, the bounding box of
    its vertices in front of the camera (each triangle projects inside its vertices' box, so every
    pixel :func:`surface_image` can hit and every texel the merge can sample is inside), widened by
    a ring of at least two z-buffer pixels (at ``zbuffer_scale``) plus two pixels, so the silhouette
    distances of the merge's z-buffer see the same background as in the whole image; corners on
    multiples of :data:`WINDOW_ALIGN`, clipped to the image. A mesh wholly outside the image gets a
    token window at the image's corner, with nothing in it."""
    from .uvmerge import project

    W, H, A = camera.width, camera.height, WINDOW_ALIGN
    xy, z = project(camera, mesh.positions)
    xy = xy[z > 1e-3]
    if len(xy) == 0:
        return 0, 0, min(A, W), min(A, H)
    pad = 2 + int(np.ceil(2.0 / max(float(zbuffer_scale), 1e-6)))
    lo = np.floor(xy.min(0)) - pad
    hi = np.ceil(xy.max(0)) + pad + 1
    if hi[0] <= 0 or hi[1] <= 0 or lo[0] >= W or lo[1] >= H:  # wholly outside the image
        return 0, 0, min(A, W), min(A, H)
    x0, y0 = (int(max(0, v // A * A)) for v in lo)
    x1, y1 = (int(min(n, -(-v // A) * A)) for v, n in zip(hi, (W, H)))
    return x0, y0, x1 - x0, y1 - y0


def stream_stacks(capture: CaptureFolder, f: int, camera, cfg: PhotometricConfig,
                  window: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(cross, parallel) (7, H, W, 3) of one camera, reading one subframe at a time (``window``
    (x0, y0, w, h): only those pixels, (7, h, w, 3), the same values as that part of the whole stacks).

    With flow alignment the tracking subframes are read first (kept as 8-bit grey for the flow),
    then every pattern subframe is read, resampled at its interpolated positions and averaged
    into its (pattern, group) slot: memory stays at the two stacks plus a few subframes (two are
    read ahead on threads; the sums run in a fixed order, so the result does not depend on timing).
    """
    from .samples import PATTERNS
    from .views import slots_of, tracking_slots

    dome, rc = capture.dome, cfg.recovery
    pos = None
    if cfg.flow.method != "none":
        if cfg.flow.method not in flw.METHODS:
            raise flw.ConfigError(f"flow.method: unknown method {cfg.flow.method!r} (one of {', '.join(flw.METHODS)})")
        ref = flw.reference_slot(dome)
        ref_img = capture.subframe(f, camera, ref, cfg.layer)
        scale = 1.0 / max(float(np.percentile(flw.channel_mean(ref_img), 99.5)), 1e-12)
        others = [k for k in tracking_slots(dome) if k != ref]
        gray = {ref: flw.to_gray8(ref_img, scale)}
        gray.update(zip(others, _prefetched(lambda k: flw.to_gray8(capture.subframe(f, camera, k, cfg.layer), scale),
                                            others)))
        pos = flw.to_positions(flw.flows_from_gray(gray, cfg.flow.method, ref, cfg.flow.scale))
        del gray
        if window is not None:  # the window's positions, still in whole-image pixels: resample reads the whole subframe
            x0, y0, w, h = window
            pos = {k: np.ascontiguousarray(p[y0:y0 + h, x0:x0 + w]) for k, p in pos.items()}
    plan = []  # (group index, pattern index, slot, number of slots averaged)
    for gi, g in enumerate((rc.cross_group, rc.parallel_group)):
        for i, p in enumerate(PATTERNS):
            ks = slots_of(dome, p, g)
            if not ks:
                raise InputError(f"{capture.root}: the schedule has no subframe with pattern {p!r} in group {g!r}")
            plan += [(gi, i, k, len(ks)) for k in ks]

    x0, y0, w, h = window if window is not None else (0, 0, camera.width, camera.height)

    def read(item):
        k = item[2]
        img = capture.subframe(f, camera, k, cfg.layer)
        return img[y0:y0 + h, x0:x0 + w] if pos is None else flw.resample(img, flw.slot_positions(pos, dome, k))

    out = [fused.aligned_empty((7, h, w, 3)) for _ in range(2)]  # the kernels read them without a copy
    for o in out:
        o.fill(0.0)
    for (gi, i, _, _), img in zip(plan, _prefetched(read, plan)):
        out[gi][i] += img
    for gi, i, n in sorted({(gi, i, n) for gi, i, _, n in plan}):
        out[gi][i] *= np.float32(1.0 / n)
    return out[0], out[1]


def recover_image(camera, cross: np.ndarray, parallel: np.ndarray, position: np.ndarray, mask: np.ndarray,
                  ctx: Context, backend: str = "auto", mesh=None, normal: np.ndarray | None = None
                  ) -> dict[str, np.ndarray]:
    """Image-space estimates of one camera.

    Args:
        cross, parallel: float32 (7, H, W, 3); position: float32 (H, W, 3) surface points
            (metres); mask: bool (H, W) pixels to recover.
        backend: as ``MergeConfig.backend`` ('auto': Dr.Jit kernels where they run, else numpy).
        mesh, normal: the frame's geometry and float32 (H, W, 3) unit surface normals facing the
            camera (:func:`surface_image` with ``normals=True``): with ``ctx.cfg.shadowing`` each
            pixel's LED visibility is traced against the mesh; None: no shadowing.

    Returns:
        name -> float32 (H, W[, C]) maps (zero outside the mask): albedo, specular, normal,
        normal_specular, normal_diffuse_r/g/b, spec_conf, diffuse_full, specular_full, mask.
    """
    shadow = mesh is not None and ctx.cfg.shadowing
    run_cfg = replace(ctx.cfg, shadowing=shadow)  # what this call runs: no shadow rays without a mesh
    refuse_unimplemented(backend, run_cfg)
    if use_fused(backend) and fused.implements(run_cfg):  # 'auto': the dome specular model and shadows run in numpy
        return fused.recover_image(camera, cross, parallel, position, mask, ctx)
    H, W = mask.shape
    m = mask.ravel()
    v = -camera.pixel_rays().reshape(-1, 3)[m].astype(np.float32)
    P = position.reshape(-1, 3)[m].astype(np.float32)
    vis = None
    if shadow:
        from .visibility import Occluder, led_visibility

        vis = led_visibility(Occluder(mesh), ctx.group_leds, P, normal.reshape(-1, 3)[m].astype(np.float32))
    rec = recover_samples(cross.reshape(7, -1, 3)[:, m], parallel.reshape(7, -1, 3)[:, m], v, P, ctx,
                          analyzer_axes(camera, v), vis)

    def img(vals):
        out = np.zeros((H * W,) + vals.shape[1:], np.float32)
        out[m] = vals
        return out.reshape((H, W) + vals.shape[1:])

    out = {"albedo": img(rec.albedo), "specular": img(rec.specular), "normal": img(rec.normal),
           "normal_specular": img(rec.normal_specular), "spec_conf": img(rec.spec_conf),
           "diffuse_full": img(rec.diffuse_full), "specular_full": img(rec.specular_full),
           "mask": mask.astype(np.float32)}
    for c, ch in enumerate("rgb"):
        out[f"normal_diffuse_{ch}"] = img(rec.normal_diffuse[:, c])
    return out


def uv_layers(maps: UVMaps) -> dict[str, np.ndarray]:
    """EXR layers of merged maps (see module docstring)."""
    out = {"albedo": maps.albedo, "specular": maps.specular, "normal": maps.normal,
           "normal_tangent": maps.normal_tangent, "normal_specular": maps.normal_specular,
           "weight": maps.weight, "views": maps.views.astype(np.float32)}
    for c, ch in enumerate("rgb"):  # views: the EXR writer copies each channel out once anyway
        out[f"normal_diffuse_{ch}"] = maps.normal_diffuse[:, :, c]
    return out


PREVIEW_MAX = 1024
"""largest tile of the preview contact sheet: bigger maps are previewed every k-th texel (4096^2 -> 1024^2)"""


def preview_maps(maps: UVMaps) -> np.ndarray:
    """uint8 contact sheet, captioned: albedo | specular | object normal | tangent normal (maps larger
    than :data:`PREVIEW_MAX` texels subsampled to it)."""
    k = max(1, -(-maps.weight.shape[0] // PREVIEW_MAX))
    w, alb, sp, nn, nt = (a[::k, ::k] for a in (maps.weight, maps.albedo, maps.specular, maps.normal, maps.normal_tangent))
    m = w > 0
    alb = linear_to_srgb8(alb)
    vmax = max(1.5, float(np.percentile(sp[m], 99))) if m.any() else 1.0
    spec = colormap8(sp, 0.0, vmax)
    spec[~m] = 0
    return contact_sheet([alb, spec, normals_to_rgb8(nn, m), normals_to_rgb8(nt, m)], cols=4,
                         labels=["albedo (sRGB)", f"specular rho_s, viridis 0-{vmax:.2g}", "object-space normal (xyz->rgb)",
                                 "tangent-space normal (xyz->rgb)"])


def recover_frame(capture: CaptureFolder, f: int, cfg: PhotometricConfig, ctx: Context, mesh, layout=None,
                  progress=None, on_image=None) -> tuple[UVMaps, dict[str, dict[str, np.ndarray]]]:
    """Recover one frame: (merged UV maps, {camera: image-space maps} if ``cfg.image_maps``).

    Views are streamed (:func:`stream_stacks`): one camera's subframes in memory at a time. With
    ``cfg.crop`` each camera works on its :func:`face_window` only (a cropped camera,
    :meth:`diffcap.stage.cameras.Camera.cropped`).
    ``on_image(camera_name, maps, window)``: if given, receives each camera's image-space maps as
    soon as they exist (e.g. to write them; ``window`` (x0, y0, W, H): the maps are pixels
    ``[y0:y0+h, x0:x0+w]`` of the camera's W x H image), and they are not kept (the returned dict is
    then empty; otherwise it holds whole-image maps).
    """
    images = {}
    if layout is None:
        layout = texel_layout(mesh, cfg.merge.size, cfg.merge.parts)

    def loader(cam, win):
        view = cam.cropped(*win)

        def load():
            if cfg.image_maps:  # before the stacks: its z-buffer's temporaries never coexist with them
                pos, mask, nrm = surface_image(view, mesh, cfg.merge.backend, normals=True)
                _flush_kernels(cfg.merge.backend)
            cross, par = stream_stacks(capture, f, cam, cfg, win)
            if cfg.image_maps:
                im = recover_image(view, cross, par, pos, mask, ctx, cfg.merge.backend, mesh, nrm)
                del pos, mask, nrm
                _flush_kernels(cfg.merge.backend)  # the image maps' temporaries, before the maps are written
                if on_image is None:
                    images[cam.name] = _whole_image(im, win, cam.width, cam.height)
                else:
                    on_image(cam.name, im, (win[0], win[1], cam.width, cam.height))
                del im
            return cross, par
        return view, load

    wins = [face_window(cam, mesh, cfg.merge.zbuffer_scale) if cfg.crop else (0, 0, cam.width, cam.height)
            for cam in capture.hs]
    views = [loader(cam, win) for cam, win in zip(capture.hs, wins)]
    dvs = [depth_view(view, mesh, cfg.merge) for view, _ in views]
    maps = merge_uv(views, mesh, layout, ctx, cfg.merge, depth_views=dvs, progress=progress)
    _flush_kernels(cfg.merge.backend)  # the accumulator and texel tables
    return maps, images


def _whole_image(maps: dict[str, np.ndarray], window, width: int, height: int) -> dict[str, np.ndarray]:
    """Image maps of a window (x0, y0, w, h) placed in the camera's whole image, zero outside."""
    x0, y0, w, h = window
    if (w, h) == (width, height):
        return maps
    out = {}
    for name, a in maps.items():
        full = np.zeros((height, width) + a.shape[2:], a.dtype)
        full[y0:y0 + h, x0:x0 + w] = a
        out[name] = full
    return out


def _flush_kernels(backend: str) -> None:
    """Hand the memory of the Dr.Jit arrays freed so far back to the system (Dr.Jit keeps freed
    blocks for its own reuse; numpy's arrays never reuse them, so at 4K they add up)."""
    if use_fused(backend):
        import drjit as dr

        dr.flush_malloc_cache()


def surface_image(camera, mesh, backend: str = "auto", normals: bool = False):
    """(position float32 (H, W, 3), mask bool (H, W)) of the mesh seen through each pixel centre;
    with ``normals`` also the hit triangles' unit normals turned toward the camera, float32 (H, W, 3).

    Ray-plane intersection with the z-buffered triangle (depth test; Dr.Jit kernels
    (``recover.photometric.fused.nearest_triangles``) or ``performer.raster`` by ``backend``), exact for the
    geometry given (ground truth or recovered).
    """
    from .uvmerge import project

    xy, z = project(camera, mesh.positions)
    F = mesh.faces[(z[mesh.faces] > 1e-3).all(1)]
    H, W = camera.height, camera.width
    if use_fused(backend):
        tri_img = fused.nearest_triangles(xy, z, F, H, W)
    else:
        from ...performer.raster import rasterize

        tri_img = rasterize(xy[F], H, W, depth=-z[F]).tri
    mask = tri_img >= 0
    flat = np.flatnonzero(mask)
    P = mesh.positions.astype(np.float64)
    tri = F[tri_img.ravel()[flat]]
    a, b, c = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
    n = np.cross(b - a, c - a)
    d = camera.rays(*np.divmod(flat, W))
    C = camera.center
    den = np.einsum("mi,mi->m", n, d)
    t = np.einsum("mi,mi->m", n, a - C) / np.where(np.abs(den) < 1e-12, 1e-12, den)
    pos = np.zeros((H * W, 3), np.float32)
    pos[flat] = C + t[:, None] * d
    if not normals:
        return pos.reshape(H, W, 3), mask
    nn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    nn *= np.where(den > 0, -1.0, 1.0)[:, None]  # toward the camera: against the ray
    nrm = np.zeros((H * W, 3), np.float32)
    nrm[flat] = nn
    return pos.reshape(H, W, 3), mask, nrm.reshape(H, W, 3)


def write_frame(out: Path, f: int, maps: UVMaps, images: dict, compression: str = "zip") -> None:
    """Write a frame's views/<cam>.exr, preview and, last (it marks the frame complete), maps.exr."""
    for cam, im in images.items():
        mapfiles.write_view(out, f, cam, im, compression)
    write_png(out / "previews" / f"{frame_name(f)}.png", preview_maps(maps))
    mapfiles.write_maps(out, f, uv_layers(maps), compression)


def frame_done(out: Path, f: int, cameras, image_maps: bool) -> bool:
    """True when a previous run wrote frame ``f`` completely (maps.exr is written last, atomically)."""
    return mapfiles.maps_path(out, f).is_file() and (
        not image_maps or all(mapfiles.view_path(out, f, c).is_file() for c in cameras))


def geometry_label(geometry) -> str:
    """How a run names its geometry in its manifest (a folder, or the source's ``label``)."""
    return getattr(geometry, "label", None) or str(Path(geometry).resolve())


def recover_and_write(cap: CaptureFolder, out: Path, f: int, cfg: PhotometricConfig, ctx: Context, geometry, tmpl,
                      layout=None):
    """Recover frame f and write its files (``maps.exr`` last); returns the texel layout used
    (topology only: the same for every frame, so it is built once and passed back in)."""
    mesh = load_geometry(f, geometry, tmpl)
    if layout is None:
        layout = texel_layout(mesh, cfg.merge.size, cfg.merge.parts)
    maps, _ = recover_frame(cap, f, cfg, ctx, mesh, layout=layout,
                            on_image=lambda cam, im, win: mapfiles.write_view(out, f, cam, im, cfg.compression, win))
    write_frame(out, f, maps, {}, cfg.compression)
    return layout


_WORKER: dict[tuple, tuple] = {}
"""per Ray worker process: (capture, context, template, layout) of the run its tasks belong to"""


def _recover_task(item) -> int:
    """A Ray task: recover and write one frame (its own files, ``maps.exr`` last, all atomic)."""
    capture, out, cfg, f, geometry, tmpl = item
    key = (str(getattr(capture, "root", capture)), out, repr(cfg))
    if key not in _WORKER:
        _WORKER.clear()
        if cfg.recovery.shadowing:  # shadow rays need a variant, as the CLI's entry point sets
            from ...core import mitsuba_env

            mitsuba_env.init("rgb")
        cap = capture if isinstance(capture, CaptureFolder) else CaptureFolder(capture)
        _WORKER[key] = (cap, Context.build(cap.dome, cfg.recovery), None)
    cap, ctx, layout = _WORKER[key]
    layout = recover_and_write(cap, Path(out), f, cfg, ctx, geometry, tmpl, layout)
    _WORKER[key] = (cap, ctx, layout)
    return f


def run_photometric(capture, out, cfg: PhotometricConfig, frames=None, geometry=None, preset: str = "",
                    template=None, ray: str | None = None, ray_cpus: int = 1):
    """``diffcap recover photometric``: every requested frame, with a progress bar; returns the RunFolder.

    Args:
        capture: the capture folder, or an opened reader (validation passes a
            :class:`diffcap.capture.truth.CaptureTruth` to read a truth ``layer``).
        geometry: a ``recover geometry`` output folder, or a callable frame -> Mesh (see :func:`load_geometry`).
        template: face model folder or ``"builtin"`` giving topology and UVs (default: the one the
            geometry run fitted, see :func:`diffcap.recover.geometry.run.fitted_template`).

    Resumable: rerun into the same ``out`` with the same config and it skips the frames already
    complete (``maps.exr`` is each frame's last file); a different config is refused.

    ``ray``: None recovers here; ``"local"`` or a cluster address runs one Ray task of
    ``ray_cpus`` CPUs per frame (:mod:`diffcap.core.raytasks`), writing the same files.
    """
    from ...core.runfolder import RunFolder, config_mismatch, progress
    from ..geometry.run import fitted_template

    cap = capture if isinstance(capture, CaptureFolder) else CaptureFolder(capture)
    cap.require_hs()
    if cfg.layer not in cap.layers:
        raise ConfigError(f"layer = {cfg.layer!r}: recovery reads the recorded layer {RECORDED!r}; the noise-free "
                          f"truth layers are for 'diffcap validate' only")
    if geometry is None:
        raise InputError("no geometry: pass --geometry DIR (a 'diffcap recover geometry' output), or "
                         "--geometry truth to use the performer's ground-truth meshes (validation only)")
    frames = list(frames) if frames is not None else cap.frames
    bad = [f for f in frames if f not in cap.frames]
    if bad:
        raise InputError(f"{cap.root}: frame(s) {bad} not in the capture (has {cap.frames})")
    out = Path(out)
    what = config_mismatch(out, cfg)  # "" for a folder not made yet
    if what:
        raise ConfigError(f"{out}: holds a recovery with {what}; use a new --out for this one")
    if ray is not None:  # before anything is written
        from ...core.raytasks import connect

        connect(ray)
    tmpl = None if callable(geometry) else load_template(template or fitted_template(geometry))
    cams = [c.name for c in cap.hs]
    label = geometry_label(geometry)
    extra = {"capture": str(cap.root.resolve()), "frames": frames, "preset": preset, "geometry": label}
    if callable(geometry):
        extra["GROUND_TRUTH_USED"] = label  # sorts first in manifest.json
    run = RunFolder(out, "recover.photometric", cfg, inputs={"calibration": cap.root / "calibration.yml"},
                    extra=extra, resumable=True)
    todo = [f for f in frames if not frame_done(out, f, cams, cfg.image_maps)]  # resume: finished frames stay
    with progress(total=len(todo), desc=f"recover {cap.root.name}" + (" (ray)" if ray else ""), unit="frame") as bar:
        if ray is not None:
            from ...core.raytasks import map_tasks

            src = capture if isinstance(capture, CaptureFolder) else str(cap.root.resolve())
            items = [(src, str(out.resolve()), cfg, f, geometry, tmpl) for f in todo]
            map_tasks(_recover_task, items, address=ray, num_cpus=ray_cpus, on_result=lambda *_: bar.update(1))
        else:
            ctx, layout = Context.build(cap.dome, cfg.recovery), None
            for f in todo:
                layout = recover_and_write(cap, out, f, cfg, ctx, geometry, tmpl, layout)
                bar.update(1)
    run.finish()
    return run
