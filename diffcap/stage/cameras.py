"""Cameras: intrinsics from sensor and lens, extrinsics from the rig layout, OpenCV calibration.

Convention (docs/NOTATION.md): OpenCV camera frame (x right, y down, z forward),
``x_cam = R @ X + t``, pixel (0, 0) is the centre of the top-left pixel, so a principal point
on the optical axis is ((W - 1)/2, (H - 1)/2). Lenses are distortion-free (the calibration
still carries the 5 OpenCV distortion coefficients, all zero).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..core.atomic import atomic_path
from ..core.errors import InputError
from .config import CameraRigConfig


@dataclass(frozen=True)
class Camera:
    """One calibrated camera.

    Fields:
        name: ``mv00``.. for machine-vision, ``hs00``.. for high-speed cameras.
        kind: ``machine_vision`` or ``high_speed`` (``virtual`` for :meth:`pinhole` cameras).
        width, height: image size, pixels.
        K: float64 (3, 3) intrinsics (pixels).
        dist: float64 (5,) OpenCV distortion (k1, k2, p1, p2, k3).
        R: float64 (3, 3) world -> camera rotation.
        t: float64 (3,) world -> camera translation, metres.
        fps, bit_depth, exposure_s, full_well_e, read_noise_e: sensor timing and noise model.
        polarizer_deg: analyzer angle in the image plane (None: no polarizer).
        origin: (x0, y0), the pixel of the whole sensor image that is pixel (0, 0) of this one
            (:meth:`cropped`; K's principal point already includes the shift; (0, 0) after
            :meth:`scaled`, whose image is its own whole image). Float32 projections
            (:func:`diffcap.recover.photometric.texels.project`) round in whole-image coordinates and
            then subtract it, which is exact at and right of / below the corner, so there a crop's
            pixel positions are the whole image's minus its corner (:meth:`whole_principal_point`).
    """

    name: str
    kind: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    fps: float
    bit_depth: int
    exposure_s: float
    full_well_e: float
    read_noise_e: float
    polarizer_deg: float | None = None
    origin: tuple[int, int] = (0, 0)

    @staticmethod
    def pinhole(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, name: str = "view") -> "Camera":
        """A virtual camera (a training-set crop, a novel view): distortion-free, no sensor, no polarizer.

        ``kind`` is ``"virtual"``; fps, bit depth, exposure and noise are 0 (nothing is recorded with it).
        """
        return Camera(name=name, kind="virtual", width=int(width), height=int(height),
                      K=np.asarray(K, np.float64), dist=np.zeros(5), R=np.asarray(R, np.float64),
                      t=np.asarray(t, np.float64), fps=0.0, bit_depth=0, exposure_s=0.0, full_well_e=0.0,
                      read_noise_e=0.0)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, float64 (3,), metres."""
        return -self.R.T @ self.t

    @property
    def forward(self) -> np.ndarray:
        """Viewing direction (camera +z) in world coordinates."""
        return self.R[2].copy()

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.K[0, 0])))

    def project(self, X: np.ndarray) -> np.ndarray:
        """World points float (M, 3) -> pixel coordinates float64 (M, 2) (cv2.projectPoints)."""
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(np.asarray(X, np.float64).reshape(-1, 1, 3), rvec, self.t, self.K, self.dist)
        return uv.reshape(-1, 2)

    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """World points (M, 3) -> camera-frame points (M, 3)."""
        return np.asarray(X, np.float64) @ self.R.T + self.t

    def pixel_rays(self) -> np.ndarray:
        """Unit world-space directions through every pixel centre, float64 (H, W, 3)."""
        j, i = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return self.rays(i, j)

    def rays(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Unit world-space directions float64 (..., 3) through the centres of pixels (rows, cols) (pinhole)."""
        i, j = np.asarray(rows, np.float64), np.asarray(cols, np.float64)
        d = np.stack([(j - self.K[0, 2]) / self.K[0, 0], (i - self.K[1, 2]) / self.K[1, 1], np.ones_like(j)], -1)
        d = d @ self.R  # camera -> world (R^T applied on the right)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def scaled(self, scale: float) -> "Camera":
        """The same camera with the image resampled by ``scale`` (e.g. 1/16 for tests).

        The pixel grid is rescaled about the image's continuous frame, so the field of view and
        the optical axis are kept: f' = f * s', c' = (c + 0.5) * s' - 0.5 with s' = W'/W.
        """
        w = max(1, int(round(self.width * scale)))
        h = max(1, int(round(self.height * scale)))
        sx, sy = w / self.width, h / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        # origin (0, 0): the scaled image is its own whole image (a crop's corner need not fall on the new grid)
        return replace(self, width=w, height=h, K=K, origin=(0, 0))

    def whole_principal_point(self) -> tuple[float, float]:
        """(cx, cy) of the whole sensor image this camera is a crop of: K's principal point plus
        ``origin`` (exact while the corner is at most twice the principal point)."""
        return float(self.K[0, 2] + self.origin[0]), float(self.K[1, 2] + self.origin[1])

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "Camera":
        """The same camera seeing only the sub-image ``[y0:y0+height, x0:x0+width]`` of its pixels:
        the principal point moves by (-x0, -y0), so pixel (i, j) of the crop is pixel
        (i + y0, j + x0) of the whole image (same ray, same projection); ``origin`` records the corner."""
        x0, y0, width, height = int(x0), int(y0), int(width), int(height)
        if width < 1 or height < 1 or x0 < 0 or y0 < 0 or x0 + width > self.width or y0 + height > self.height:
            raise ValueError(f"{self.name}: crop {width}x{height} at ({x0}, {y0}) is not inside its "
                             f"{self.width}x{self.height} image")
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return replace(self, width=width, height=height, K=K, origin=(self.origin[0] + x0, self.origin[1] + y0))

    def mitsuba_to_world(self) -> np.ndarray:
        """float64 (4, 4) Mitsuba sensor ``to_world`` (Mitsuba camera-local x left, y up, z forward)."""
        M = np.eye(4)
        M[:3, :3] = self.R.T @ np.diag([-1.0, -1.0, 1.0])
        M[:3, 3] = self.center
        return M


def look_at_R(center: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenCV world -> camera rotation for a camera at ``center`` looking at ``target`` (image up ~ ``up``)."""
    z = np.asarray(target, np.float64) - np.asarray(center, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def make_rig(cfg: CameraRigConfig) -> list[Camera]:
    """All cameras of one rig config: every (elevation, yaw) pair, elevation-major, looking at the origin."""
    prefix = {"machine_vision": "mv", "high_speed": "hs"}.get(cfg.kind)
    if prefix is None:
        raise ValueError(f"unknown camera kind {cfg.kind!r}")
    f_px = cfg.focal_mm * 1e-3 / (cfg.pixel_pitch_um * 1e-6)
    K = np.array([[f_px, 0, (cfg.width - 1) / 2.0], [0, f_px, (cfg.height - 1) / 2.0], [0, 0, 1.0]])
    cams = []
    for el in cfg.elevation_deg:
        for yaw in cfg.yaw_deg:
            e, a = math.radians(el), math.radians(yaw)
            C = cfg.distance * np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
            R = look_at_R(C, np.zeros(3))
            cams.append(Camera(name=f"{prefix}{len(cams):02d}", kind=cfg.kind, width=cfg.width, height=cfg.height,
                               K=K.copy(), dist=np.zeros(5), R=R, t=-R @ C, fps=cfg.fps, bit_depth=cfg.bit_depth,
                               exposure_s=cfg.exposure_s, full_well_e=cfg.full_well_e,
                               read_noise_e=cfg.read_noise_e, polarizer_deg=cfg.polarizer_deg))
    return cams


def write_calibration(cameras, path: str | Path) -> Path:
    """Write an OpenCV FileStorage YAML: ``cameras`` (names), then per camera K, dist, R, t and metadata."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        fs.write("camera_count", len(cameras))
        fs.write("cameras", ",".join(c.name for c in cameras))
        for c in cameras:
            fs.startWriteStruct(c.name, cv2.FILE_NODE_MAP)
            fs.write("kind", c.kind)
            fs.write("image_width", c.width)
            fs.write("image_height", c.height)
            fs.write("K", c.K)
            fs.write("dist", c.dist.reshape(1, 5))
            fs.write("R", c.R)
            fs.write("t", c.t.reshape(3, 1))
            fs.write("fps", float(c.fps))
            fs.write("bit_depth", c.bit_depth)
            fs.write("exposure_s", float(c.exposure_s))
            fs.write("full_well_e", float(c.full_well_e))
            fs.write("read_noise_e", float(c.read_noise_e))
            fs.write("polarizer_deg", -1.0 if c.polarizer_deg is None else float(c.polarizer_deg))
            fs.endWriteStruct()
        fs.release()
    return path


MAX_CALIBRATION_BYTES = 4 << 20
"""Largest calibration file read (a rig of hundreds of cameras is tens of kB)."""

_CAMERA_KEYS = ("kind", "K", "dist", "R", "t", "image_width", "image_height", "fps", "bit_depth", "exposure_s",
                "full_well_e", "read_noise_e", "polarizer_deg")
"""The entries of one camera's map (the first five are a string and four matrices, the rest numbers)."""


class _Matrix(dict):
    """The mapping (rows, cols, dt, data) of one ``!!opencv-matrix`` node."""


class _CalibrationLoader(yaml.SafeLoader):
    """PyYAML's safe loader plus OpenCV's ``!!opencv-matrix`` tag (kept as its mapping)."""


_CalibrationLoader.add_constructor(
    "tag:yaml.org,2002:opencv-matrix", lambda loader, node: _Matrix(loader.construct_mapping(node, deep=True)))


def _number(v, what: str) -> float:
    """A finite number (a YAML int or float, or a string that parses as one: ``1e5``)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise ValueError(f"{what} is not a number")
    try:
        x = float(v)
    except ValueError:
        raise ValueError(f"{what} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{what} is not finite")
    return x


def _matrix(node, what: str, shape: tuple[int, int]) -> np.ndarray:
    """A ``!!opencv-matrix`` of ``shape`` (a vector may be stored as a row or a column) -> float64."""
    if not isinstance(node, _Matrix):
        raise ValueError(f"{what} is not an opencv-matrix")
    missing = [k for k in ("rows", "cols", "dt", "data") if k not in node]
    if missing:
        raise ValueError(f"{what}: no {', '.join(missing)}")
    rows, cols, data = node["rows"], node["cols"], node["data"]
    if type(rows) is not int or type(cols) is not int:
        raise ValueError(f"{what}: rows and cols must be integers")
    if node.get("dt") not in ("d", "f"):
        raise ValueError(f"{what}: element type {node.get('dt')!r} is not 'd' or 'f'")
    allowed = (shape, shape[::-1]) if 1 in shape else (shape,)
    if (rows, cols) not in allowed:
        raise ValueError(f"{what} is {rows}x{cols}, not {shape[0]}x{shape[1]}")
    if not isinstance(data, list) or len(data) != rows * cols:
        raise ValueError(f"{what}: data must be a list of {rows * cols} numbers")
    return np.array([_number(x, what) for x in data], np.float64).reshape(shape)


def read_calibration(path: str | Path) -> list[Camera]:
    """Read cameras written by :func:`write_calibration`; a malformed file raises InputError.

    The file is parsed with PyYAML's safe loader (plus OpenCV's ``!!opencv-matrix`` tag), not
    with OpenCV: reading malformed matrices (a misspelt ``cols`` key) with OpenCV's FileStorage
    reader damaged its heap, and a process reading such files later aborted (``malloc(): invalid
    size``), which no exception handler can catch. Every value is type- and shape-checked before a :class:`Camera` is built.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calibration file not found")
    if path.stat().st_size > MAX_CALIBRATION_BYTES:
        raise InputError(f"{path}: larger than {MAX_CALIBRATION_BYTES >> 20} MiB: not a calibration file")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a readable OpenCV FileStorage file (byte {exc.start} is not UTF-8)") from None
    if text.startswith("%YAML:"):  # OpenCV < 4 writes a directive PyYAML does not parse
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        root = yaml.load(text, Loader=_CalibrationLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        problem = " ".join(str(getattr(exc, "problem", None) or type(exc).__name__).split())
        raise InputError(f"{path}: not a readable OpenCV FileStorage YAML file ({problem}{at})") from None
    except (RecursionError, ValueError, TypeError) as exc:  # deeply nested, or an unhashable key
        raise InputError(f"{path}: not a readable OpenCV FileStorage YAML file ({type(exc).__name__})") from None
    if not isinstance(root, dict):
        raise InputError(f"{path}: not a readable OpenCV FileStorage file (its root is not a map)")
    names = root.get("cameras")
    if not isinstance(names, str) or not names:
        raise InputError(f"{path}: no 'cameras' entry (a comma-separated list of camera names)")
    cams = []
    for name in names.split(","):
        n = root.get(name)
        if n is None:
            raise InputError(f"{path}: camera {name!r} listed but missing")
        try:
            if not isinstance(n, dict):
                raise ValueError("not a map")
            missing = [k for k in _CAMERA_KEYS if k not in n]
            if missing:
                raise ValueError(f"no {', '.join(missing)}")
            if not isinstance(n["kind"], str):
                raise ValueError("kind is not a string")
            num = {k: _number(n[k], k) for k in _CAMERA_KEYS[5:]}
            for k in ("image_width", "image_height", "bit_depth"):
                if num[k] != int(num[k]) or num[k] < 1:
                    raise ValueError(f"{k} must be a positive integer")
            pol = num["polarizer_deg"]
            cams.append(Camera(
                name=name, kind=n["kind"], width=int(num["image_width"]), height=int(num["image_height"]),
                K=_matrix(n["K"], "K", (3, 3)), dist=_matrix(n["dist"], "dist", (1, 5)).reshape(5),
                R=_matrix(n["R"], "R", (3, 3)), t=_matrix(n["t"], "t", (3, 1)).reshape(3),
                fps=num["fps"], bit_depth=int(num["bit_depth"]), exposure_s=num["exposure_s"],
                full_well_e=num["full_well_e"], read_noise_e=num["read_noise_e"],
                polarizer_deg=None if pol < 0 else pol))
        except (ValueError, TypeError, OverflowError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(f"{path}: camera {name!r} is malformed ({msg})") from None
    return cams
