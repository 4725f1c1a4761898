"""Footage -> aligned square face crops (the expression encoder's input), torch-free.

Footage is a video file OpenCV reads (mp4, avi, ...) or a folder of images (png, jpg), read as
8-bit sRGB and returned as linear RGB. Two ways to find the face:

- **Known camera** (footage rendered by diffcap): a calibration file beside the footage,
  ``<video>.calibration.json`` or ``<folder>/calibration.json``, format
  ``diffcap.footage_calibration``::

      {"format": "diffcap.footage_calibration", "camera": {"K", "R", "t", "width", "height"},
       "head_centre": [x, y, z], "crop_extent": 0.25}

  The crop is the square of side ``crop_extent`` metres at the head centre's depth, centred on
  its projection (``camera`` is an OpenCV pinhole camera, a ``cameras.json`` record of docs/TRAINING_SET.md).
- **Detected** (other footage): OpenCV's Haar frontal-face cascade from ``cv2.data`` (shipped
  with OpenCV, nothing downloaded), the largest detection per frame; frames without one take
  the box interpolated from their neighbours; the box centre and side are then smoothed over
  time by a centred moving average (:func:`smooth_boxes`).

Crops are float32 (F, S, S, 3) linear RGB, pixels outside the frame 0.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core.errors import InputError
from ..dataset.layout import camera_from_json, camera_to_json
from ..stage.cameras import Camera

CALIBRATION_FORMAT = "diffcap.footage_calibration"
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
CASCADE = "haarcascade_frontalface_default.xml"


@dataclass(frozen=True)
class Calibration:
    """The known camera of diffcap-rendered footage (see module doc)."""

    camera: Camera
    head_centre: np.ndarray
    """float64 (3,) world metres."""
    crop_extent: float
    """Crop side at the head centre's depth, metres."""


@dataclass(frozen=True)
class Footage:
    """Frames of a video or image folder.

    Fields:
        frames: uint8 (F, H, W, 3) sRGB, RGB order.
        fps: frames per second (the video's; 24 for an image folder).
        calibration: the known camera, or None (faces are detected).
        source: the path read.
    """

    frames: np.ndarray
    fps: float
    calibration: Calibration | None
    source: Path


def srgb8_to_linear(img8: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> float32 linear RGB in [0, 1] (IEC 61966-2-1)."""
    x = img8.astype(np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _read_video(path: Path, max_frames: int) -> tuple[list[np.ndarray], float]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: not a video OpenCV can read")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 24.0
    frames = []
    while not max_frames or len(frames) < max_frames:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    if not frames:
        raise InputError(f"{path}: no frames could be decoded (not a video, or an empty one)")
    return frames, fps


def _read_folder(path: Path, max_frames: int) -> list[np.ndarray]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if max_frames:
        files = files[:max_frames]
    if not files:
        raise InputError(f"{path}: no images ({', '.join(IMAGE_EXTS)}) in the folder")
    frames = []
    for f in files:
        bgr = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{f}: not an image OpenCV can read")
        if frames and bgr.shape != frames[0].shape[:2] + (3,):
            raise InputError(f"{f}: {bgr.shape[1]}x{bgr.shape[0]}, the folder's first image is "
                             f"{frames[0].shape[1]}x{frames[0].shape[0]}")
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return frames


def calibration_path(path: Path) -> Path:
    """Where the calibration of footage ``path`` lives (it may not exist)."""
    return path / "calibration.json" if path.is_dir() else path.with_name(path.name + ".calibration.json")


def read_calibration(path: Path) -> Calibration:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable calibration ({exc})") from None
    if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
        raise InputError(f"{path}: format must be {CALIBRATION_FORMAT!r}")
    try:
        centre = np.asarray(d["head_centre"], np.float64)
        extent = float(d["crop_extent"])
        cam = camera_from_json(d["camera"], str(path), name="footage")
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: bad calibration ({type(exc).__name__}: {exc})") from None
    if centre.shape != (3,) or not extent > 0:
        raise InputError(f"{path}: head_centre must be 3 numbers and crop_extent > 0")
    return Calibration(cam, centre, extent)


def write_calibration(path: Path, cal: Calibration) -> None:
    from ..core.atomic import write_text

    write_text(path, json.dumps({"format": CALIBRATION_FORMAT, "camera": camera_to_json(cal.camera),
                                 "head_centre": cal.head_centre.tolist(), "crop_extent": cal.crop_extent}, indent=1))


def read_footage(path: str | Path, max_frames: int = 0) -> Footage:
    """Read a video file or an image folder (and its calibration, when there is one)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: footage not found")
    if p.is_dir():
        frames, fps = _read_folder(p, max_frames), 24.0
    else:
        frames, fps = _read_video(p, max_frames)
    cp = calibration_path(p)
    cal = read_calibration(cp) if cp.is_file() else None
    return Footage(np.stack(frames), fps, cal, p)


# -- crop boxes ---------------------------------------------------------------------------------
def known_camera_box(cal: Calibration) -> np.ndarray:
    """(cx, cy, side) in pixels of the crop square of a calibrated camera."""
    cam = cal.camera
    depth = float((cam.R @ cal.head_centre + cam.t)[2])
    if depth <= 0:
        raise InputError("calibration: the head centre is behind the camera")
    cx, cy = cam.project(cal.head_centre[None])[0]
    return np.array([cx, cy, cam.K[1, 1] * cal.crop_extent / depth])


def detect_boxes(frames: np.ndarray, scale: float = 1.4) -> np.ndarray:
    """Largest Haar face per frame -> float64 (F, 3) (cx, cy, side * scale); NaN where none."""
    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + CASCADE)
    if cascade.empty():
        raise InputError(f"OpenCV's {CASCADE} could not be loaded from {cv2.data.haarcascades}")
    out = np.full((len(frames), 3), np.nan)
    for k, f in enumerate(frames):
        gray = cv2.equalizeHist(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY))
        side = min(gray.shape)
        det = cascade.detectMultiScale(gray, scaleFactor=1.1, minNeighbors=5, minSize=(max(24, side // 8),) * 2)
        if len(det):
            x, y, w, h = max(det, key=lambda b: b[2] * b[3])
            out[k] = (x + (w - 1) / 2, y + (h - 1) / 2, max(w, h) * scale)
    return out


def smooth_boxes(boxes: np.ndarray, window: int) -> np.ndarray:
    """Fill missing boxes (NaN rows) by linear interpolation in time, then a centred moving
    average of ``window`` frames (edges padded with the end values). (F, 3) -> (F, 3).

    Raises:
        InputError: no frame has a box.
    """
    b = np.asarray(boxes, np.float64)
    ok = ~np.isnan(b).any(1)
    if not ok.any():
        raise InputError("no face found in any frame (OpenCV Haar frontal-face cascade)")
    t = np.arange(len(b))
    filled = np.stack([np.interp(t, t[ok], b[ok, c]) for c in range(3)], 1)
    w = max(1, int(window))
    if w == 1 or len(b) == 1:
        return filled
    pad = np.pad(filled, ((w // 2, w - 1 - w // 2), (0, 0)), mode="edge")
    kernel = np.ones(w) / w
    return np.stack([np.convolve(pad[:, c], kernel, mode="valid") for c in range(3)], 1)


def crop(frame: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """Square crop of a uint8 frame resampled to size x size, float32 linear RGB.

    ``box`` is (cx, cy, side) in pixels, centre in OpenCV index coordinates (pixel (0, 0)'s
    centre is (0, 0)); downsampling averages (box pre-filter of the zoom factor)."""
    cx, cy, s = (float(v) for v in box)
    a = size / s
    M = np.array([[a, 0.0, size / 2 - 0.5 - a * cx], [0.0, a, size / 2 - 0.5 - a * cy]])
    lin = srgb8_to_linear(frame)
    if a < 1:
        k = int(np.ceil(1 / a)) | 1
        lin = cv2.blur(lin, (k, k))
    return cv2.warpAffine(lin, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def face_crops(footage: Footage, size: int, smooth_window: int = 5, detect_scale: float = 1.4):
    """-> (crops float32 (F, size, size, 3) linear RGB, boxes float64 (F, 3), method name)."""
    if footage.calibration is not None:
        boxes = np.repeat(known_camera_box(footage.calibration)[None], len(footage.frames), 0)
        method = "known_camera"
    else:
        boxes = smooth_boxes(detect_boxes(footage.frames, detect_scale), smooth_window)
        method = "haar"
    crops = np.stack([crop(f, b, size) for f, b in zip(footage.frames, boxes)])
    return crops, boxes, method
