"""The ground-truth switch: a training set built from a performer run's truth.

Geometry maps, head poses and textures come straight from the run; the face crops come from a
capture dataset when one is given (not yet: the capture package is later work) and are
otherwise rendered here with Mitsuba (:mod:`diffcap.dataset.crops`), one fixed stage camera per
view on a ring in front of the face, aligned by projecting fixed landmark vertices.

The run is used through the read side of the performer run API (duck-typed, so the built-in
:class:`~diffcap.dataset.toy.ToyPerformer` works too): ``n_frames``, ``fps``, ``neutral_frame``,
``mesh(f)`` (posed world mesh), ``maps(f)``, ``neutral_maps()``, ``neutral_mesh()``,
``geometry_map(f, with_mask=True)`` (head frame), ``pose(f)``; optional ``segments()``,
``performance.segments``, ``info["geomap_uv_box"]`` and ``landmark_ids()``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import InputError
from ..core.runfolder import progress
from ..core.structures import Mesh, PBRMaps
from . import crops as crops_mod
from .layout import CROP_SIZE, GEOMETRY_SIZE, TEXTURE_SIZE, PointLight, TrainingSetWriter, segment_splits


@dataclass(frozen=True)
class BuildConfig:
    """How ``dataset build`` renders crops and splits frames."""

    views: list[tuple[float, float]] = field(default_factory=lambda: [(-30.0, 0.0), (0.0, 5.0), (30.0, 0.0)])
    """Stage cameras as (azimuth, elevation) degrees around the world +y axis, 0 = in front (+z)."""
    distance: float = 0.6
    """Camera distance from the head centre, metres."""
    crop_extent: float = 0.25
    """Crop side at the landmark centroid, metres."""
    spp: int = 32
    """Samples per pixel of the crop renders."""
    segment_length: int = 8
    """Frames per segment when the run does not name its segments (or with ``chunk_segments``)."""
    chunk_segments: bool = False
    """Split into chunks of ``segment_length`` consecutive frames even when the run names its segments
    (a short script's labelled parts can be a frame or two: too short to measure frame-to-frame jitter)."""
    test_fraction: float = 0.25
    """Fraction of segments (at least one) held out for testing, spread over the performance
    (``layout.segment_splits``)."""
    val_fraction: float = 0.2
    """Fraction of segments (at least one) held out for model selection (0 = none)."""
    max_frames: int = 0
    """Use only the first N frames (0 = all)."""

    def __post_init__(self):
        if self.spp < 1:
            raise ValueError(f"spp must be >= 1, got {self.spp}")
        if self.max_frames < 0:
            raise ValueError(f"max_frames must be >= 0 (0 = all), got {self.max_frames}")
        if self.segment_length < 1:
            raise ValueError(f"segment_length must be >= 1, got {self.segment_length}")
        if not 0.0 <= self.test_fraction < 1.0:
            raise ValueError(f"test_fraction must lie in [0, 1), got {self.test_fraction}")
        if self.distance <= 0 or self.crop_extent <= 0:
            raise ValueError("distance and crop_extent must be > 0 (metres)")


def _view_centre(az: float, el: float, dist: float) -> np.ndarray:
    a, e = np.radians(az), np.radians(el)
    return dist * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])


def default_landmarks(mesh: Mesh) -> np.ndarray:
    """Fixed landmark vertex ids of a face mesh: the most frontal vertex (nose tip) and the
    vertices nearest to four points around it on the neutral mesh's bounding box."""
    P = mesh.positions.astype(np.float64)
    lo, hi = P.min(0), P.max(0)
    c, s = 0.5 * (lo + hi), 0.5 * (hi - lo)
    nose = int(np.argmax(P[:, 2]))
    ids = [nose]
    for dx, dy in ((-0.4, 0.3), (0.4, 0.3), (-0.3, -0.45), (0.3, -0.45)):
        target = np.array([c[0] + dx * s[0], c[1] + dy * s[1], P[nose, 2]])
        front = P[:, 2] > c[2]
        d = np.linalg.norm(P - target, axis=1) + np.where(front, 0.0, 1e3)
        ids.append(int(np.argmin(d)))
    return np.array(ids)


def _segments(run, n: int, seg_len: int, chunks: bool = False) -> list[tuple[str, list[int]]]:
    """(name, frame ids) per performance segment: the run's own ``segments()``, else the labelled
    parts of its ``performance.segments`` ((label, t0, t1); frames between parts form their own
    segments), else (or with ``chunks``) chunks of ``seg_len`` frames."""
    if chunks:
        return [(f"seg{k // seg_len:03d}", list(range(k, min(n, k + seg_len)))) for k in range(0, n, seg_len)]
    seg = getattr(run, "segments", None)
    if callable(seg):
        out = [(name, [f for f in ids if f < n]) for name, ids in seg()]
        return [(name, ids) for name, ids in out if ids]
    parts = list(getattr(getattr(run, "performance", None), "segments", ()) or ())
    if parts:
        fps = float(run.fps)
        labels = []
        for f in range(n):
            t = f / fps
            k = next((k for k, p in enumerate(parts) if p[1] <= t < p[2]), None)
            labels.append(f"{k:03d}_{parts[k][0]}" if k is not None else None)
        out: list[tuple[str, list[int]]] = []
        for f, lab in enumerate(labels):
            if out and (lab == out[-1][0] or (lab is None and out[-1][0].startswith("gap"))):
                out[-1][1].append(f)
            else:
                out.append((lab or f"gap{f:05d}", [f]))
        return out
    return [(f"seg{k // seg_len:03d}", list(range(k, min(n, k + seg_len)))) for k in range(0, n, seg_len)]


def _resize(a: np.ndarray, size: int, interp=cv2.INTER_AREA) -> np.ndarray:
    a = np.asarray(a, np.float32)
    if a.shape[0] == size and a.shape[1] == size:
        return a
    if a.shape[0] < size:
        interp = cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(a, (size, size), interpolation=interp))


def _gmap(run, f) -> tuple[np.ndarray, np.ndarray]:
    """Frame f's head-frame geometry map and mask, resampled to GEOMETRY_SIZE."""
    P, m = run.geometry_map(f, with_mask=True)
    P = _resize(P, GEOMETRY_SIZE, cv2.INTER_LINEAR)
    m = (_resize(np.asarray(m, np.float32), GEOMETRY_SIZE, cv2.INTER_LINEAR) > 0.999).astype(np.float32)
    return P * m[..., None], m


def _texture_triplet(maps: PBRMaps, size: int):
    n = _resize(maps.normal, size)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)
    return _resize(maps.albedo, size), n.astype(np.float32), _resize(maps.specular, size)


def build_from_truth(run, out: str | Path, cfg: BuildConfig = BuildConfig(), seed: int = 0,
                     lights=crops_mod.DEFAULT_LIGHTS) -> Path:
    """Write a ``source="ground_truth"`` training set from ``run`` into ``out``; returns index.json's path."""
    n = int(run.n_frames) if not cfg.max_frames else min(int(run.n_frames), cfg.max_frames)
    if n < 2:
        raise InputError(f"performer run has {n} frame(s); a training set needs at least 2")
    segs = _segments(run, n, cfg.segment_length, cfg.chunk_segments)
    if len(segs) < 2:
        raise InputError(f"{n} frames make {len(segs)} segment(s); need >= 2 for a train/test split "
                         f"(lower segment_length, now {cfg.segment_length})")
    val, test = segment_splits([name for name, _ in segs], cfg.val_fraction, cfg.test_fraction)
    views = [f"v{k:02d}" for k in range(len(cfg.views))]
    centres = {v: _view_centre(az, el, cfg.distance) for v, (az, el) in zip(views, cfg.views)}
    neutral = run.neutral_mesh()
    lm = run.landmark_ids() if hasattr(run, "landmark_ids") else default_landmarks(neutral)
    box = getattr(run, "info", {}).get("geomap_uv_box", (0.0, 0.0, 1.0, 1.0))
    w = TrainingSetWriter(out, "ground_truth", views, crop_size=CROP_SIZE, geometry_size=GEOMETRY_SIZE,
                          texture_size=TEXTURE_SIZE, geometry_uv_box=box)
    w.set_neutral(run.neutral_maps(), neutral, *_gmap(run, getattr(run, "neutral_frame", None)))
    w.set_lights([PointLight(tuple(L.position), tuple(L.intensity)) for L in lights])
    fps = float(getattr(run, "fps", 24.0))
    for name, ids in progress(segs, desc="dataset build (segments)"):
        for f in ids:
            mesh = run.mesh(f)
            maps = run.maps(f)
            cams = {v: crops_mod.aligned_crop_camera(centres[v], mesh.positions[lm], cfg.crop_extent, CROP_SIZE)
                    for v in views}
            P, F, UV, N, _ = mesh.render_arrays()
            crops, masks = crops_mod.render_crops(P, F, UV, maps.albedo, cams, lights, spp=cfg.spp, seed=seed + f,
                                                  normals=N)
            G, Gm = _gmap(run, f)
            R, t = run.pose(f)
            w.add_frame(f, f / fps, name, crops=crops, masks=masks, geometry=G, geometry_mask=Gm, R=R, t=t,
                        textures=_texture_triplet(maps, TEXTURE_SIZE), cameras=cams)
    return w.close(test, extra={"builder": "diffcap.dataset.from_truth", "performer": type(run).__name__},
                   val_segments=val)


def open_performer(path: str, frames: int = 0, seed: int = 0):
    """``"toy"`` -> the built-in :class:`ToyPerformer` (``frames`` frames); else a performer run folder."""
    if path == "toy":
        from .toy import ToyPerformer

        return ToyPerformer(n_frames=frames or 24, seed=seed)
    try:
        from ..performer.run import PerformerRun
    except ModuleNotFoundError:
        raise InputError("the performer package (diffcap.performer.run) is not available; use --performer toy") from None
    return PerformerRun.open(path)
