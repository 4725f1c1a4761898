"""The neural asset's training set from *recovered* data (``source="recovered"``).

Reads three run folders of the capture pipeline and writes the layout of docs/TRAINING_SET.md
through :class:`~diffcap.dataset.layout.TrainingSetWriter`:

- ``geometry``: ``diffcap recover geometry`` output: ``fNNNN.npz`` (fitted positions, world),
  ``frames/fNNNN/geometry.exr`` (pose-free geometry map over the face tile), ``fit.json`` (pose);
- ``stabilized``: ``diffcap recover stabilize`` output: ``frames/fNNNN/maps.exr`` (albedo,
  specular, normal_tangent aligned to the neutral);
- ``capture``: the capture (docs/CAPTURE_LAYOUT.md) for the machine-vision images (``rgb`` layer,
  through :class:`diffcap.capture.layout.CaptureFolder`: no truth is read).

Topology, UVs and landmarks come from the face template the geometry run fitted (its manifest's
``template``).

Per frame and per chosen machine-vision camera, the crop is an aligned view of that camera's
image: a virtual camera at the same centre, rotated to look at the centroid of the fitted mesh's
landmark vertices and zoomed so that ``crop_extent`` metres span the crop
(:func:`~diffcap.dataset.crops.aligned_crop_camera`); since only the rotation and intrinsics
change, the crop is the homography ``K_mv R_mv R_crop^T K_crop^-1`` of the image (OpenCV
``warpPerspective``). The mask is the warped foreground mask. Frames are split into segments of
``segment_length`` consecutive frames; ``layout.segment_splits`` picks the val and test segments.
Recovered textures carry no roughness: the neutral roughness is the constant ``roughness``.
The crops' light is stored with the set (``lights.json`` + ``dome.toml``, :func:`mv_lighting`): the
dome pattern of the machine-vision slot.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..capture.layout import CaptureFolder
from ..core.errors import InputError
from ..recover import mapfiles
from ..recover.geometry.run import fitted_template, positions_path, read_fit, read_geometry_map
from ..core.runfolder import progress
from ..core.structures import PBRMaps
from ..stage.lighting import LightSpec
from .layout import CROP_SIZE, GEOMETRY_SIZE, TEXTURE_SIZE, Camera, TrainingSetWriter, segment_splits


@dataclass(frozen=True)
class RecoveredBuildConfig:
    """How the recovered training set is cut."""

    views: list[str] = field(default_factory=lambda: ["mv09", "mv11", "mv12", "mv14"])
    """Machine-vision cameras whose crops the set carries (view ids ``v00``.. in this order)."""
    crop_extent: float = 0.26
    """Crop side at the landmark centroid, metres."""
    segment_length: int = 8
    """Frames per segment."""
    test_fraction: float = 0.25
    """Fraction of segments (at least one) held out for testing, spread over the frames
    (``layout.segment_splits``)."""
    val_fraction: float = 0.2
    """Fraction of segments held out for model selection (0 = none)."""
    roughness: float = 0.35
    """Constant GGX roughness of the neutral textures (not recovered)."""
    mask_level: float = 0.03
    """Foreground threshold of the machine-vision images (see recover.geometry.run.foreground_mask)."""


def mv_lighting(dome) -> LightSpec:
    """The light of the machine-vision images (so of the crops): the dome pattern of the schedule's
    machine-vision slot (``timing.machine_vision_slot``, a full-on ``both`` subframe)."""
    from ..stage.schedule import subframes

    spec = subframes(dome)[dome.config.timing.machine_vision_slot].spec
    return LightSpec("dome", pattern=spec.pattern, group=spec.group)


def crop_image(img: np.ndarray, cam, crop: Camera) -> np.ndarray:
    """Resample an image (H, W, C) of stage camera ``cam`` into the crop camera (same centre)."""
    Hm = cam.K @ cam.R @ crop.R.T @ np.linalg.inv(crop.K)  # crop pixel -> camera pixel
    out = cv2.warpPerspective(np.ascontiguousarray(img, np.float32), Hm, (crop.width, crop.height),
                              flags=cv2.INTER_AREA | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out


def _resize(a: np.ndarray, size: int) -> np.ndarray:
    a = np.asarray(a, np.float32)
    interp = cv2.INTER_AREA if a.shape[0] > size else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(a, (size, size), interpolation=interp))


def _read_stab(root: Path, f: int):
    L = mapfiles.read_maps(root, f)
    return L["albedo"], L["specular"], L["normal_tangent"]


def _segments(frames: list[int], seg_len: int) -> list[tuple[str, list[int]]]:
    return [(f"seg{k // seg_len:03d}", frames[k:k + seg_len]) for k in range(0, len(frames), seg_len)]


def build_from_recovered(geometry_dir, stabilized_dir, capture_dir, out, cfg: RecoveredBuildConfig = RecoveredBuildConfig(),
                         frames=None) -> Path:
    """Write a ``source="recovered"`` training set; returns index.json's path."""
    from ..performer.facemodel import load_face_model
    from ..recover.geometry.run import foreground_mask
    from . import crops as crops_mod

    gdir, sdir = Path(geometry_dir), Path(stabilized_dir)
    cap = CaptureFolder(capture_dir)
    gm_path = gdir / "metrics.json"
    if not gm_path.is_file():
        raise InputError(f"{gdir}: not a 'recover geometry' output (no metrics.json)")
    gmeta = json.loads(gm_path.read_text())
    have = [f for f in gmeta["frames"] if mapfiles.maps_path(sdir, f).is_file()]
    frames = list(frames) if frames is not None else have
    missing = [f for f in frames if f not in have]
    if missing:
        raise InputError(f"frame(s) {missing} lack recovered geometry or stabilized textures")
    segs = _segments(sorted(frames), cfg.segment_length)
    if len(segs) < 2:
        raise InputError(f"{len(frames)} frames make {len(segs)} segment(s); need >= 2 for a train/test split "
                         f"(lower segment_length, now {cfg.segment_length})")
    val, test = segment_splits([name for name, _ in segs], cfg.val_fraction, cfg.test_fraction)
    cams = {c.name: c for c in cap.mv}
    bad = [v for v in cfg.views if v not in cams]
    if bad:
        raise InputError(f"{capture_dir}: machine-vision camera(s) {bad} not in the capture (has {sorted(cams)})")
    model = load_face_model(fitted_template(gdir))
    from ..recover.geometry.pipeline import uv_box
    from ..recover.geometry.pose import model_vertex_sets

    lm = model_vertex_sets(model).get("landmarks")
    if lm is None or (lm < 0).any():
        lm = model.part_vertices("face")
    views = [f"v{k:02d}" for k in range(len(cfg.views))]
    w = TrainingSetWriter(out, "recovered", views, crop_size=CROP_SIZE, geometry_size=GEOMETRY_SIZE,
                          texture_size=TEXTURE_SIZE, geometry_uv_box=uv_box(model, "face"))
    nf = int(gmeta["neutral_frame"])
    if nf not in have:
        raise InputError(f"the neutral frame {nf} lacks stabilized textures")
    na, ns, nn = _read_stab(sdir, nf)
    neutral_pos = np.load(positions_path(gdir, nf))["positions"]
    fit0 = read_fit(gdir, nf)
    R0, t0 = np.asarray(fit0["R"]), np.asarray(fit0["t"])
    ngeo, ngmask = read_geometry_map(gdir, nf)
    template = model.neutral_mesh().with_positions(((neutral_pos - t0) @ R0).astype(np.float32))
    w.set_neutral(PBRMaps(na, ns, np.full(ns.shape, cfg.roughness, np.float32), nn), template,
                  _resize(ngeo, GEOMETRY_SIZE), (_resize(ngmask, GEOMETRY_SIZE) > 0.999).astype(np.float32))
    w.set_lights([mv_lighting(cap.dome)], cap.dome)
    fps = float(cap.dome.config.timing.machine_vision_hz)
    for name, ids in progress(segs, desc="dataset from recovered (segments)"):
        for f in ids:
            pos = np.load(positions_path(gdir, f))["positions"]
            fit = read_fit(gdir, f)
            geo, geo_mask = read_geometry_map(gdir, f)
            gmask = (_resize(geo_mask, GEOMETRY_SIZE) > 0.999).astype(np.float32)
            crops, masks, ccams = {}, {}, {}
            for v, cname in zip(views, cfg.views):
                cam = cams[cname]
                img = cap.mv_image(f, cam)
                cc = crops_mod.aligned_crop_camera(cam.center, pos[lm], cfg.crop_extent, CROP_SIZE)
                m = crop_image(foreground_mask(img, cfg.mask_level)[..., None], cam, cc)
                m = m[..., 0] if m.ndim == 3 else m
                crops[v] = crop_image(img, cam, cc) * m[..., None]
                masks[v] = np.clip(m, 0.0, 1.0)
                ccams[v] = cc
            a, s, n = _read_stab(sdir, f)
            n = _resize(n, TEXTURE_SIZE)
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)
            w.add_frame(f, f / fps, name, crops=crops, masks=masks, geometry=_resize(geo, GEOMETRY_SIZE) * gmask[..., None],
                        geometry_mask=gmask, R=np.asarray(fit["R"]), t=np.asarray(fit["t"]),
                        textures=(_resize(a, TEXTURE_SIZE), n.astype(np.float32), _resize(s, TEXTURE_SIZE)), cameras=ccams)
    return w.close(test, extra={"builder": "diffcap.dataset.from_recovered", "geometry": str(gdir.resolve()),
                                "stabilized": str(sdir.resolve()), "capture": str(Path(capture_dir).resolve()),
                                "mv_views": list(cfg.views)}, val_segments=val)
