"""Video-driven asset (Sec. 6.1): footage -> per-frame geometry and textures, production exports.

``apply_video(checkpoint, footage, out, cfg)`` crops the face in every frame
(:mod:`diffcap.apps.footage`: the known camera of diffcap-rendered footage, else OpenCV's Haar
cascade with temporal smoothing), runs Eq. 19 per frame and writes into the run folder ``out``::

    frames/fNNNN/mesh.ply, mesh.obj     per-frame meshes (PLY: template topology; OBJ: UVs, split at seams)
    frames/fNNNN/geometry.exr           decoded geometry map, P.XYZ head-frame metres + mask
    frames/fNNNN/textures.exr           full-resolution albedo, normal, specular, roughness (HALF;
                                         roughness: the asset's neutral map, it decodes none)
    frames/fNNNN/wrinkles.exr           the wrinkle maps W apart, upsampled to full resolution
    sequence.glb                         animated glTF 2.0 (one mesh per frame, STEP scale animation)
    preview.mp4                          crop | decoded geometry (normals) | albedo, per frame (mp4v)
    render.exr, render.png               Mitsuba render of one frame from ``cfg.view``
    jitter.json                          temporal stability (:class:`Jitter`)
    crops.png, config.toml, manifest.json

A frame folder whose files all exist is skipped when the job is re-run with the same config
(resume); another config in the same folder is refused (:class:`diffcap.core.runfolder.RunFolder`).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core import exr, preview
from ..core.atomic import write_text
from ..core.frames import frame_dir
from ..core.runfolder import RunFolder, progress
from . import export
from .footage import face_crops, read_footage
from .predict import Asset
from .render import ViewConfig, pbr_maps, render_mesh

FRAME_FILES = ("mesh.ply", "mesh.obj", "geometry.exr", "textures.exr", "wrinkles.exr")


@dataclass(frozen=True)
class VideoConfig:
    """``diffcap apply video`` settings."""

    max_frames: int = 0
    """Read at most this many frames (0 = all)."""
    smooth_window: int = 5
    """Frames of the moving average over detected crop boxes (Haar path only)."""
    detect_scale: float = 1.4
    """Crop side / Haar detection side."""
    roughness: float = 0.35
    """GGX alpha everywhere when the asset carries no neutral roughness map (checkpoints of older
    code; the manifest's ``roughness`` says which was used). Otherwise the exported and rendered
    roughness is the training set's neutral map (:meth:`Asset.roughness`): the asset decodes none."""
    textures: bool = True
    """Write the per-frame full-resolution texture sets."""
    rigid_fraction: float = 0.2
    """Fraction of driven vertices counted as rigid for the jitter measure (Asset.rigid_vertices)."""
    render_frame: int = -1
    """Frame rendered with Mitsuba (-1 = the middle frame)."""
    preview_size: int = 128
    """Side of each panel of preview.mp4."""
    view: ViewConfig = field(default_factory=ViewConfig)
    """Camera and lighting of the Mitsuba render."""


@dataclass(frozen=True)
class Jitter:
    """Frame-to-frame motion of head-frame vertices, millimetres (the asset ignores head pose,
    so a rigid vertex should not move at all): RMS and max over consecutive frame pairs of
    |x_{t+1} - x_t|, over the rigid vertices and over every driven vertex."""

    rigid_rms_mm: float
    rigid_max_mm: float
    all_rms_mm: float
    n_rigid: int
    n_pairs: int


@dataclass(frozen=True)
class VideoResult:
    """What :func:`apply_video` produced."""

    vertices: np.ndarray
    """float32 (F, N, 3) head-frame metres."""
    boxes: np.ndarray
    """float64 (F, 3) crop boxes (cx, cy, side) in footage pixels."""
    method: str
    """``known_camera`` or ``haar``."""
    jitter: Jitter
    fps: float


def jitter(vertices: np.ndarray, rigid: np.ndarray, driven: np.ndarray) -> Jitter:
    """:class:`Jitter` of a vertex sequence (F, N, 3) metres."""
    if len(vertices) < 2:
        return Jitter(0.0, 0.0, 0.0, len(rigid), 0)
    d = np.linalg.norm(np.diff(vertices.astype(np.float64), axis=0), axis=2) * 1000.0
    return Jitter(float(np.sqrt((d[:, rigid] ** 2).mean())), float(d[:, rigid].max()),
                  float(np.sqrt((d[:, driven] ** 2).mean())), int(len(rigid)), int(len(d)))


def _panel(a8: np.ndarray, s: int) -> np.ndarray:
    import cv2

    return cv2.resize(a8, (s, s), interpolation=cv2.INTER_AREA if a8.shape[0] > s else cv2.INTER_NEAREST)


def _geometry_rgb(gmap: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Shading normals of a geometry map (G, G, 3) as RGB8 (background black)."""
    du = np.gradient(gmap, axis=1)
    dv = -np.gradient(gmap, axis=0)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return preview.normals_to_rgb8(n, mask > 0.5)


def apply_video(checkpoint, footage, out, cfg: VideoConfig = VideoConfig(), device: str = "cpu") -> VideoResult:
    """Run the video-driven asset (module doc); returns the vertices, boxes and jitter."""
    out = Path(out)
    config = {"checkpoint": str(checkpoint), "footage": str(footage), **asdict(cfg)}
    asset = Asset.load(checkpoint, device)
    fo = read_footage(footage, cfg.max_frames)
    crops, boxes, method = face_crops(fo, asset.model.cfg.image_size, cfg.smooth_window, cfg.detect_scale)
    rf = RunFolder(out, "apps.video", config, inputs={"checkpoint": checkpoint},
                   extra={"crop_method": method, "n_frames": int(len(crops)), "roughness": asset.roughness_source},
                   resumable=True)
    ze = asset.encode(asset.images(crops))
    gmaps, W = asset.decode(ze)
    V = asset.vertices(gmaps)
    mask = asset.geometry_mask
    rough = asset.roughness(cfg.roughness)
    pv = []
    for k in progress(range(len(V)), desc="apply video"):
        d = frame_dir(out, k)
        mesh = asset.template.with_positions(V[k])
        full = None
        needed = FRAME_FILES if cfg.textures else FRAME_FILES[:3]
        if not all((d / f).is_file() for f in needed):
            export.write_ply(d / "mesh.ply", mesh)
            export.write_obj(d / "mesh.obj", mesh)
            exr.write_exr(d / "geometry.exr", {"P": gmaps[k], "mask": mask}, components={"P": "XYZ"})
            if cfg.textures:
                full, wup = asset.full_textures(W[k])
                export.write_texture_set(d, full, wup, rough)
        s = cfg.preview_size
        alb = asset.full_textures(W[k])[0][..., :3] if full is None else full[..., :3]
        pv.append(np.concatenate([_panel(preview.linear_to_srgb8(np.clip(crops[k], 0, 1)), s),
                                  _panel(_geometry_rgb(gmaps[k], mask), s),
                                  _panel(preview.linear_to_srgb8(np.clip(alb, 0, 1)), s)], axis=1))
    export.write_glb(out / "sequence.glb", asset.template, V, fo.fps)
    export.write_mp4(out / "preview.mp4", pv, fo.fps)
    step = max(1, len(pv) // 12)
    shown = list(range(0, len(pv), step))
    c = min(3, len(shown))
    preview.write_png(out / "crops.png", preview.titled_grid(
        [pv[k] for k in shown], c, ["input crop | geometry map | albedo"] * c,
        [f"frames {', '.join(str(k) for k in shown[i:i + c])}" for i in range(0, len(shown), c)],
        "video-driven asset: each panel the footage crop, the decoded geometry map (xyz as rgb), the albedo"))
    rk = len(V) // 2 if cfg.render_frame < 0 else min(cfg.render_frame, len(V) - 1)
    stack = asset.full_textures(W[rk])[0]
    img = render_mesh(asset.template.with_positions(V[rk]), pbr_maps(stack, rough), cfg.view)
    exr.write_exr(out / "render.exr", {"rgb": img}, components={"rgb": "RGB"})
    preview.write_png(out / "render.png", preview.linear_to_srgb8(img, preview.auto_exposure(img)))
    rigid = asset.rigid_vertices(cfg.rigid_fraction)
    driven = np.nonzero(np.abs(V - asset.template.positions[None]).max((0, 2)) > 0)[0]
    jit = jitter(V, rigid, driven if len(driven) else rigid)
    write_text(out / "jitter.json", json.dumps(asdict(jit), indent=1))
    rf.finish()
    return VideoResult(V, boxes, method, jit, fo.fps)
