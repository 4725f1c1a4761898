"""A toy performer with known expression, pose and textures (ground truth for tests and demos).

The "face" is a height-field patch (an ellipsoidal cap with a nose) on a regular grid whose UV
is the normalised (x, y): one UV island, no seams, so the mesh is welded (good for projective
vertex gradients, docs/MITSUBA_FINDINGS.md) and its geometry map is an exact bilinear resampling
of the vertex grid. Three expression weights deform it (``jaw_open``, ``smile``, ``brow_raise``) and
add wrinkles to albedo / normal / specular. It offers the read side of the performer run API
(``n_frames``, ``fps``, ``mesh``, ``maps``, ``neutral_maps``, ``geometry_map``, ``pose``,
``weights``, ``segments``), so ``from_truth`` builds a training set from it exactly as from a
performer run. Frame f of segment s: weights are smooth curves per segment; head pose small.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.structures import Mesh, PBRMaps

EXPRESSIONS = ("jaw_open", "smile", "brow_raise")
HALF_W, HALF_H = 0.08, 0.10  # metres


def _grid(n: int):
    xs = np.linspace(-HALF_W, HALF_W, n)
    ys = np.linspace(-HALF_H, HALF_H, n)
    X, Y = np.meshgrid(xs, ys)  # row k = y index (bottom to top)
    return X, Y


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


SKIN = (0.62, 0.42, 0.33)


def identity_params(identity: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Shape (cap depth, nose height, nose width factors) and skin albedo (linear RGB) of toy
    identity ``identity``; 0 is the original toy face (all factors 1, :data:`SKIN`)."""
    if not identity:
        return (1.0, 1.0, 1.0), SKIN
    rng = np.random.default_rng([int(identity), 0x70E])
    shape = tuple(float(v) for v in rng.uniform((0.75, 0.5, 0.7), (1.25, 1.6, 1.5)))
    skin = tuple(float(v) for v in np.asarray(SKIN) * rng.uniform(0.6, 1.2, 3))
    return shape, skin


def toy_positions(n: int, w: np.ndarray, shape: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> np.ndarray:
    """Head-frame vertex grid float64 (n, n, 3) for expression weights ``w`` (3,) and identity
    ``shape`` factors (:func:`identity_params`)."""
    X, Y = _grid(n)
    Z = 0.07 * shape[0] * np.sqrt(np.maximum(0.0, 1 - (X / 0.11) ** 2 - (Y / 0.14) ** 2))
    Z += 0.02 * shape[1] * np.exp(-(X ** 2 + (Y + 0.005) ** 2) / (2 * (0.012 * shape[2]) ** 2))
    jaw = _smooth((-0.03 - Y) / 0.07)
    mouth = np.exp(-((Y + 0.05) ** 2) / (2 * 0.015 ** 2)) * np.exp(-(X ** 2) / (2 * 0.04 ** 2))
    brow = _smooth((Y - 0.03) / 0.05)
    dx = w[1] * 0.012 * (X / HALF_W) * mouth
    dy = -w[0] * 0.03 * jaw + w[1] * 0.015 * mouth * np.abs(X / HALF_W) + w[2] * 0.015 * brow
    dz = -w[0] * 0.006 * jaw + w[1] * 0.004 * mouth
    return np.stack([X + dx, Y + dy, Z + dz], axis=-1)


def toy_maps(size: int, w: np.ndarray, skin: tuple[float, float, float] = SKIN) -> PBRMaps:
    """Toy PBR textures (size x size), UV images with row 0 at v = 1; ``skin``: base albedo."""
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    u = (j + 0.5) / size
    v = 1 - (i + 0.5) / size
    x = (u - 0.5) * 2 * HALF_W
    y = (v - 0.5) * 2 * HALF_H
    alb = np.empty((size, size, 3))
    alb[:] = skin
    for ex in (-0.035, 0.035):
        eye = np.exp(-(((x - ex) / 0.012) ** 2 + ((y - 0.03) / 0.006) ** 2))
        alb *= 1 - 0.8 * eye[..., None]
    lip = np.exp(-(((y + 0.05) / 0.006) ** 2 + (x / 0.03) ** 4))
    alb = alb * (1 - lip[..., None]) + lip[..., None] * np.array([0.55, 0.15, 0.15])
    forehead = _smooth((y - 0.05) / 0.02) * np.cos(2 * np.pi * y / 0.008) * np.exp(-(x / 0.05) ** 2)
    naso = np.exp(-((np.abs(x) - 0.03 - 0.3 * (y + 0.02)) / 0.003) ** 2) * np.exp(-((y + 0.02) / 0.03) ** 2)
    height = w[2] * 0.5 * forehead + w[1] * naso + w[0] * 0.3 * lip
    alb *= 1 - 0.25 * (w[2] * np.abs(forehead) + w[1] * naso)[..., None]
    gy, gx = np.gradient(height)
    n = np.stack([-gx * 4.0, gy * 4.0, np.ones_like(gx)], axis=-1)  # +v is image up (-row)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    spec = 0.5 + 0.3 * (w[2] * np.abs(forehead) + w[1] * naso)
    rough = np.full((size, size), 0.35)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return PBRMaps(f32(alb), f32(spec), f32(rough), f32(n))


def _rot(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


@dataclass
class ToyPerformer:
    """The toy performer run (see module doc).

    Args:
        n_frames: number of frames; segment_length: frames per performance segment.
        grid: vertices per side; texture_size: neutral/dynamic texture size; seed: randomness of
            the expression curves and poses; pose_deg / pose_m: head pose amplitudes.
    """

    n_frames: int = 24
    segment_length: int = 6
    grid: int = 33
    texture_size: int = 512
    seed: int = 0
    pose_deg: float = 4.0
    pose_m: float = 0.004
    fps: float = 24.0
    identity: int = 0
    """Face shape and skin of another toy person (:func:`identity_params`; 0 = the original)."""

    def __post_init__(self):
        self._shape, self._skin = identity_params(self.identity)
        rng = np.random.default_rng(self.seed)
        n_seg = (self.n_frames + self.segment_length - 1) // self.segment_length
        self._w = np.zeros((self.n_frames, 3))
        self._pose = np.zeros((self.n_frames, 6))
        for s in range(n_seg):
            f = np.arange(s * self.segment_length, min(self.n_frames, (s + 1) * self.segment_length))
            tt = (f - f[0]) / max(1, self.segment_length - 1)
            a, ph = rng.uniform(0.2, 1.0, 3), rng.uniform(0, 2 * np.pi, 3)
            base = rng.uniform(0, 1, 3)
            self._w[f] = np.clip(base + 0.5 * a * np.sin(2 * np.pi * 0.7 * tt[:, None] + ph), 0, 1)
            ang, off = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
            self._pose[f, :3] = np.radians(self.pose_deg) * (ang + 0.3 * np.sin(np.pi * tt[:, None]))
            self._pose[f, 3:] = self.pose_m * (off + 0.3 * np.cos(np.pi * tt[:, None]))
        self.neutral_frame = None
        self.expression_names = EXPRESSIONS
        n = self.grid
        k = np.arange(n * n).reshape(n, n)
        a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, 1:].ravel(), k[1:, :-1].ravel()
        self._faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
        X, Y = _grid(n)
        self._uv = np.stack([(X.ravel() + HALF_W) / (2 * HALF_W), (Y.ravel() + HALF_H) / (2 * HALF_H)], 1).astype(np.float32)

    # -- performer run API ---------------------------------------------------------------------
    def segments(self) -> list[tuple[str, list[int]]]:
        """(name, frame ids) per performance segment."""
        out = []
        for s in range(0, self.n_frames, self.segment_length):
            out.append((f"seg{s // self.segment_length:02d}", list(range(s, min(self.n_frames, s + self.segment_length)))))
        return out

    def weights(self, f: int) -> np.ndarray:
        """Expression weights float64 (3,) of frame f (order :data:`EXPRESSIONS`)."""
        return self._w[f].copy()

    def pose(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """Head pose (R (3, 3), t (3,)), ``X_world = R @ X_head + t``."""
        p = self._pose[f]
        return _rot(*p[:3]), p[3:].copy()

    def _mesh(self, P: np.ndarray) -> Mesh:
        return Mesh(P.reshape(-1, 3).astype(np.float32), self._faces, self._uv, self._faces.copy(),
                    {"skin": np.arange(len(self._faces), dtype=np.int32)})

    def neutral_mesh(self) -> Mesh:
        return self._mesh(toy_positions(self.grid, np.zeros(3), self._shape))

    def head_mesh(self, f: int) -> Mesh:
        """Frame f's mesh in the head frame (no pose)."""
        return self._mesh(toy_positions(self.grid, self._w[f], self._shape))

    def mesh(self, f: int) -> Mesh:
        """Frame f's mesh, world frame (posed)."""
        R, t = self.pose(f)
        P = toy_positions(self.grid, self._w[f], self._shape).reshape(-1, 3) @ R.T + t
        return self._mesh(P)

    def maps(self, f: int) -> PBRMaps:
        return toy_maps(self.texture_size, self._w[f], self._skin)

    def neutral_maps(self) -> PBRMaps:
        return toy_maps(self.texture_size, np.zeros(3), self._skin)

    def geometry_map(self, f: int | None, with_mask: bool = False, size: int = 256):
        """Positions float32 (size, size, 3) of the un-posed (head-frame) surface, metres, and with
        ``with_mask`` the mask float32 (size, size); ``f=None``: the neutral."""
        P = toy_positions(self.grid, np.zeros(3) if f is None else self._w[f], self._shape)
        j, i = np.meshgrid(np.arange(size), np.arange(size))
        u = (j + 0.5) / size
        v = 1 - (i + 0.5) / size
        gx = (u * (self.grid - 1)).astype(np.float32)
        gy = (v * (self.grid - 1)).astype(np.float32)
        out = cv2.remap(P.astype(np.float32), gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return (out, np.ones((size, size), np.float32)) if with_mask else out

    def landmark_ids(self) -> np.ndarray:
        """Fixed landmark vertices (nose tip, eye centres, mouth corners, chin) of the grid."""
        n = self.grid
        idx = lambda x, y: int(round((y + HALF_H) / (2 * HALF_H) * (n - 1))) * n + int(round((x + HALF_W) / (2 * HALF_W) * (n - 1)))  # noqa: E731
        return np.array([idx(0, 0), idx(-0.035, 0.03), idx(0.035, 0.03), idx(-0.03, -0.05), idx(0.03, -0.05), idx(0, -0.09)])
