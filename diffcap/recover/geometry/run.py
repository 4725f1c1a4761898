"""``diffcap recover geometry CAPTURE --out DIR``: a capture folder -> per-frame fitted meshes,
head poses and geometry maps (errors vs the truth: ``diffcap validate --geometry-run DIR``).

Input: the recorded part of the capture (:class:`diffcap.capture.layout.CaptureFolder`:
``calibration.yml``, ``dome.toml``, ``frames/fNNNN/mv/mvXX.exr`` layer ``rgb``) and the face
template fitted to it (``model``: an ICT-FaceKit folder or ``builtin``; ``--template``). The neutral
frame is ``neutral_frame`` (the capture script opens with a neutral face at frame 0);
``neutral_expression`` says whether the performer held a neutral face there. Foreground masks are not part of a capture: the background of the dome is black,
so a pixel is foreground when its luminance exceeds ``mask_level`` times the 99th percentile
(morphologically opened and closed, soft edge by a 1-pixel blur).

Output::

    DIR/config.toml, manifest.json     run folder (resolved GeometryConfig, versions, checksums;
                                       manifest ``template``: the face model fitted)
    DIR/fNNNN.npz                      positions float32 (N, 3) world metres, template vertex order
                                       (``recover photometric --geometry DIR`` reads these)
    DIR/frames/fNNNN/geometry.exr      P.XYZ pose-free geometry map (metres), mask
    DIR/frames/fNNNN/fit.json          pose R, t (vs the neutral frame), identity, weights, fit RMS, points
    DIR/metrics.json                   frames, neutral frame, views, image size, template, fit RMS
    DIR/previews/geometry.png          geometry-map normals per frame
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ...capture.layout import CaptureFolder
from ...core import exr
from ...core.atomic import write_text
from ...core.errors import InputError
from ...core.frames import frame_dir, frame_name
from ...core.preview import normals_to_rgb8, titled_grid, write_png
from ...core.runfolder import RunFolder
from .pipeline import FrameGeometry, GeometryConfig, recover_sequence, select_cameras


@dataclass(frozen=True)
class GeometryRunConfig:
    """A geometry run (eval/geometry_*.toml)."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    """The pipeline."""
    mask_level: float = 0.03
    """Foreground = luminance above this fraction of the image's 99th percentile."""
    model: str = ""
    """Face template: an ICT-FaceKit folder or 'builtin' (empty: the default ICT folder, see
    diffcap.performer.facemodel.resolve_model_path)."""
    neutral_frame: int = 0
    """Capture frame fitted first as the neutral; the capture script opens with the neutral face at
    frame 0. When it is not among the frames recovered, the first one is used (and its expression fitted)."""
    neutral_expression: bool = True
    """``neutral_frame`` shows a neutral expression (identity solved with zero expression weights)."""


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
    imgs = np.stack([capture.mv_image(f, cam) for cam in cameras]).astype(np.float32)
    return imgs, np.stack([foreground_mask(i, level) for i in imgs])


def _resample(imgs: np.ndarray, masks: np.ndarray, cams) -> tuple[np.ndarray, np.ndarray]:
    if imgs.shape[2] == cams[0].width and imgs.shape[1] == cams[0].height:
        return imgs, masks
    size = (cams[0].width, cams[0].height)
    return (np.stack([cv2.resize(i, size, interpolation=cv2.INTER_AREA) for i in imgs]),
            np.stack([cv2.resize(m, size, interpolation=cv2.INTER_AREA) for m in masks]))


def positions_path(out, f: int) -> Path:
    """``OUT/fNNNN.npz``: frame f's fitted positions (template vertex order, world metres)."""
    return Path(out) / f"{frame_name(f)}.npz"


def read_fit(out, f: int) -> dict:
    """Frame f's ``frames/fNNNN/fit.json`` (pose R, t vs the neutral frame, identity, weights, fit RMS)."""
    p = frame_dir(out, f) / "fit.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: missing or unreadable ({exc})") from None


def read_geometry_map(out, f: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame f's ``frames/fNNNN/geometry.exr``: (P float32 (S, S, 3) pose-free metres, mask float32 (S, S))."""
    L = exr.read_layers(frame_dir(out, f) / "geometry.exr", {"P": "XYZ", "mask": None})
    return L["P"], L["mask"][..., 0]


def fitted_template(out) -> str | None:
    """The face template a ``recover geometry`` run fitted (its manifest's ``template``), or None
    for a folder without one (meshes from elsewhere: the default template)."""
    try:
        return json.loads((Path(out) / "manifest.json").read_text()).get("template") or None
    except (OSError, ValueError):
        return None


def write_frame(out: Path, r: FrameGeometry) -> None:
    """A frame's npz, geometry map and fit record."""
    from ...core.atomic import atomic_path

    with atomic_path(positions_path(out, r.frame)) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, positions=r.mesh.positions.astype(np.float32))
    d = frame_dir(out, r.frame)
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
    c = min(6, len(tiles))
    rows = [f"frames {', '.join(str(r.frame) for r in results[:12][i:i + c])}" for i in range(0, len(tiles), c)]
    return titled_grid(tiles, c, [""] * c, rows, "recovered geometry maps (pose-free), shaded by their normals (xyz->rgb)")


def run_geometry(capture_dir, out, cfg: GeometryRunConfig = GeometryRunConfig(), frames=None, preset: str = ""):
    """Recover every requested frame of a capture; returns (RunFolder, results, metrics dict)."""
    from ...performer.facemodel import load_face_model, resolve_model_path

    cap = CaptureFolder(capture_dir)
    frames = list(frames) if frames is not None else list(cap.frames)
    if not frames:
        raise InputError(f"{capture_dir}: the capture lists no frames")
    missing = [f for f in frames if f not in cap.frames]
    if missing:
        raise InputError(f"{capture_dir}: frame(s) {missing} not in the capture (has {cap.frames})")
    mv = cap.mv
    if len(mv) < 2:
        raise InputError(f"{capture_dir}: {len(mv)} machine-vision camera(s); multi-view stereo needs >= 2")
    g = cfg.geometry
    cams = select_cameras(mv, list(g.views), g.image_scale)
    template = resolve_model_path(cfg.model or None)
    model = load_face_model(template)
    neutral, truly_neutral = cfg.neutral_frame, cfg.neutral_expression
    if neutral not in frames:
        neutral, truly_neutral = frames[0], False
    run = RunFolder(out, "recover.geometry", cfg, seed=0,
                    inputs={"calibration": cap.root / "calibration.yml"},
                    extra={"capture": str(Path(capture_dir).resolve()), "preset": preset, "frames": frames,
                           "template": str(template)})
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
                     "views": [c.name for c in cams], "image_size": [cams[0].width, cams[0].height],
                     "template": str(template), "fit_rms_mm": [float(r.fit.rms * 1e3) for r in results]}
    write_text(outp / "metrics.json", json.dumps(metrics, indent=1))
    run.finish()
    return run, results, metrics
