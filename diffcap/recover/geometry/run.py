"""``diffcap recover geometry CAPTURE --out DIR``: a capture folder -> per-frame fitted meshes,
head poses, geometry maps, and (when the capture names its performer run) errors vs the truth.

Input: the capture layout of docs/CAPTURE_LAYOUT.md (``calibration.yml``, ``frames/fNNNN/mv/mvXX.exr``
layer ``rgb``). Foreground masks are not part of a capture: the background of the dome is black,
so a pixel is foreground when its luminance exceeds ``mask_level`` times the 99th percentile
(morphologically opened and closed, soft edge by a 1-pixel blur).

Output::

    DIR/config.toml, manifest.json     run folder (resolved GeometryConfig, versions, checksums)
    DIR/fNNNN.npz                      positions float32 (N, 3) world metres, template vertex order
                                       (``recover photometric --geometry DIR`` reads these)
    DIR/frames/fNNNN/geometry.exr      P.XYZ pose-free geometry map (metres), mask
    DIR/frames/fNNNN/fit.json          pose R, t (vs the neutral frame), identity, weights, fit RMS, points
    DIR/metrics.json                   per-frame face-region vertex error (mm, mean/p95/max) and pose
                                       error (deg, mm) vs the performer's truth, when available
    DIR/previews/geometry.png          geometry-map normals per frame; previews/error_curve.png
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ...core import exr
from ...core.atomic import write_text
from ...core.errors import InputError
from ...core.preview import contact_sheet, normals_to_rgb8, write_png
from ...core.runfolder import RunFolder
from .pipeline import FrameGeometry, GeometryConfig, error_table, pose_errors, recover_sequence, select_cameras


@dataclass(frozen=True)
class GeometryRunConfig:
    """A geometry run (eval/geometry_*.toml)."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    """The pipeline."""
    mask_level: float = 0.03
    """Foreground = luminance above this fraction of the image's 99th percentile."""
    model: str = ""
    """Face model path (empty: the performer run's model, else the default ICT folder)."""


def foreground_mask(img: np.ndarray, level: float = 0.03) -> np.ndarray:
    """float32 (H, W) soft foreground mask of a linear RGB image (H, W, 3) on a black background."""
    lum = np.asarray(img, np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    p = float(np.percentile(lum, 99))
    m = (lum > level * max(p, 1e-12)).astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    m = cv2.morphologyEx(cv2.morphologyEx(m, cv2.MORPH_OPEN, k), cv2.MORPH_CLOSE, k)
    return cv2.GaussianBlur(m.astype(np.float32), (3, 3), 0.5)


def read_mv_frame(capture, f: int, cameras, level: float) -> tuple[np.ndarray, np.ndarray]:
    """(images float32 (V, H, W, 3), masks float32 (V, H, W)) of one frame's machine-vision views."""
    imgs = []
    for cam in cameras:
        p = capture.frame_dir(f) / "mv" / f"{cam.name}.exr"
        if not p.is_file():
            raise InputError(f"{p}: missing machine-vision image of camera {cam.name}, frame {f}")
        imgs.append(exr.read_layers(p, {"rgb": "RGB"}, shape=(cam.height, cam.width))["rgb"])
    imgs = np.stack(imgs).astype(np.float32)
    return imgs, np.stack([foreground_mask(i, level) for i in imgs])


def _resample(imgs: np.ndarray, masks: np.ndarray, cams) -> tuple[np.ndarray, np.ndarray]:
    if imgs.shape[2] == cams[0].width and imgs.shape[1] == cams[0].height:
        return imgs, masks
    size = (cams[0].width, cams[0].height)
    return (np.stack([cv2.resize(i, size, interpolation=cv2.INTER_AREA) for i in imgs]),
            np.stack([cv2.resize(m, size, interpolation=cv2.INTER_AREA) for m in masks]))


def write_frame(out: Path, r: FrameGeometry) -> None:
    """A frame's npz, geometry map and fit record."""
    from ...core.atomic import atomic_path

    with atomic_path(out / f"f{r.frame:04d}.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, positions=r.mesh.positions.astype(np.float32))
    d = out / "frames" / f"f{r.frame:04d}"
    exr.write_exr(d / "geometry.exr", {"P": r.geometry, "mask": r.geometry_mask.astype(np.float32)},
                  components={"P": "XYZ"}, metadata={"frame": r.frame})
    write_text(d / "fit.json", json.dumps({
        "frame": r.frame, "R": r.R.tolist(), "t": r.t.tolist(), "identity": r.fit.identity.tolist(),
        "weights": r.fit.weights.tolist(), "fit_rms_mm": r.fit.rms * 1e3, "matched": r.fit.matched,
        "points": r.points}, indent=1))


def geometry_preview(results: list[FrameGeometry]) -> np.ndarray:
    """uint8 sheet of the pose-free geometry maps shaded by their normals."""
    tiles = []
    for r in results[:12]:
        g = r.geometry.astype(np.float64)
        n = np.cross(np.gradient(g, axis=1), -np.gradient(g, axis=0))
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        tiles.append(normals_to_rgb8(n, r.geometry_mask))
    return contact_sheet(tiles, cols=min(6, len(tiles)))


def error_curve_png(path: Path, rows: list[dict]) -> None:
    """Per-frame mean and p95 vertex error (mm) as a PNG line plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ...core.atomic import atomic_path

    fr = [r["frame"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3), dpi=100)
    ax.plot(fr, [r["mean_mm"] for r in rows], "o-", label="mean")
    ax.plot(fr, [r["p95_mm"] for r in rows], "s--", label="95th pct")
    ax.set_xlabel("frame")
    ax.set_ylabel("face-region vertex error (mm)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def run_geometry(capture_dir, out, cfg: GeometryRunConfig = GeometryRunConfig(), frames=None, preset: str = ""):
    """Recover every requested frame of a capture; returns (RunFolder, results, metrics dict)."""
    from ...performer.facemodel import load_face_model
    from ..photometric.pipeline import CaptureFolder

    cap = CaptureFolder(capture_dir)
    frames = list(frames) if frames is not None else list(cap.frames)
    if not frames:
        raise InputError(f"{capture_dir}: the capture lists no frames")
    missing = [f for f in frames if f not in cap.frames]
    if missing:
        raise InputError(f"{capture_dir}: frame(s) {missing} not in the capture (has {cap.frames})")
    mv = [c for c in cap.cameras.values() if c.kind == "machine_vision"]
    if len(mv) < 2:
        raise InputError(f"{capture_dir}: {len(mv)} machine-vision camera(s); multi-view stereo needs >= 2")
    g = cfg.geometry
    cams = select_cameras(mv, list(g.views), g.image_scale)
    run_perf = None
    try:
        run_perf = cap.performer()
    except (InputError, KeyError, OSError):
        run_perf = None
    model = load_face_model(cfg.model or (run_perf.model_path if run_perf is not None else None))
    neutral = frames[0]
    truly_neutral = False
    if run_perf is not None and run_perf.neutral_frame in frames:
        neutral, truly_neutral = run_perf.neutral_frame, True
    run = RunFolder(out, "recover.geometry", cfg, seed=0,
                    inputs={"calibration": cap.root / "calibration.yml"},
                    extra={"capture": str(Path(capture_dir).resolve()), "preset": preset, "frames": frames})
    outp = Path(out)
    by_name = {c.name: c for c in mv}
    src = [by_name[c.name] for c in cams]

    def loader(f):
        return lambda: _resample(*read_mv_frame(cap, f, src, cfg.mask_level), cams)

    data = [(f, loader(f), None) for f in frames]
    results = recover_sequence(data, cams, model, g, neutral=neutral, neutral_is_neutral=truly_neutral,
                               on_frame=lambda r: write_frame(outp, r))
    write_png(outp / "previews" / "geometry.png", geometry_preview(results))
    metrics: dict = {"frames": frames, "neutral_frame": neutral, "neutral_is_neutral": truly_neutral,
                     "views": [c.name for c in cams], "image_size": [cams[0].width, cams[0].height]}
    if run_perf is not None:
        truth = {f: run_perf.mesh_at(cap.frame_time(f)).positions for f in frames}
        rows = error_table(results, truth, model)
        poses = {f: run_perf.performance.pose_at(cap.frame_time(f)) for f in frames}
        metrics["vertex_error"] = rows
        metrics["pose_error"] = pose_errors(results, poses, poses[neutral])
        metrics["summary"] = {"mean_mm": float(np.mean([r["mean_mm"] for r in rows])),
                              "p95_mm": float(np.mean([r["p95_mm"] for r in rows]))}
        error_curve_png(outp / "previews" / "error_curve.png", rows)
    write_text(outp / "metrics.json", json.dumps(metrics, indent=1))
    run.finish()
    return run, results, metrics
