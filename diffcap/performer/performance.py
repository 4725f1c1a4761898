"""Performances: expression weights and rigid head pose as smooth (C1) functions of time.

A :class:`Performance` stores keys (times, weights, head angles, translations) and evaluates
them with shape-preserving piecewise-cubic Hermite interpolation (PCHIP, continuously
differentiable; no overshoot, so weights keyed in [0, 1] stay in [0, 1]). It can therefore be
evaluated at any time, e.g. at the 912 Hz subframes inside one 1/24 s frame.

Head pose: angles (yaw about +y, pitch about +x, roll about +z, radians) give
``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)``; with translation t (metres) a model point x goes to
``R @ x + t`` (rigid about the world origin, the head centre).

Time: seconds from the start; frame f is sampled at ``t = f / fps`` (the start of its interval
[f/fps, (f+1)/fps), docs/NOTATION.md).
"""
from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..core.atomic import write_text
from ..core.errors import InputError


def euler_to_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """float64 (3, 3) rotation ``Ry(yaw) @ Rx(pitch) @ Rz(roll)`` (radians)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def matrix_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`euler_to_matrix` for |pitch| < 90 degrees: (yaw, pitch, roll) radians."""
    pitch = float(np.arcsin(np.clip(-R[1, 2], -1, 1)))
    yaw = float(np.arctan2(R[0, 2], R[2, 2]))
    roll = float(np.arctan2(R[1, 0], R[1, 1]))
    return yaw, pitch, roll


@dataclass(frozen=True)
class Performance:
    """Expression weights and head pose over time.

    Fields:
        expression_names: E names, the order of every weight vector (the model's order).
        key_times: float64 (K,), seconds, strictly increasing, first 0.
        key_weights: float32 (K, E), expression weights at the keys, in [0, 1].
        pose_times: float64 (Q,), seconds, strictly increasing: the head-pose keys.
        key_angles: float64 (Q, 3), head (yaw, pitch, roll) in radians at the pose keys.
        key_translation: float64 (Q, 3), head translation in metres at the pose keys.
        duration: seconds covered; n_frames = round(duration * fps).
        fps: frame rate of the sampled frames (24).
        neutral_frame: index of the neutral reference frame (weights 0, identity pose).
        segments: (label, t0, t1) of the script's parts (e.g. ``("emotion:happy", 4.0, 5.0)``).
    """

    expression_names: tuple
    key_times: np.ndarray
    key_weights: np.ndarray
    pose_times: np.ndarray
    key_angles: np.ndarray
    key_translation: np.ndarray
    duration: float
    fps: float = 24.0
    neutral_frame: int = 0
    segments: tuple = field(default=())

    def __post_init__(self):
        t = np.asarray(self.key_times, np.float64)
        K, E = len(t), len(self.expression_names)
        if K < 2 or not np.all(np.diff(t) > 0):
            raise ValueError("Performance.key_times must hold >= 2 strictly increasing times")
        if np.asarray(self.key_weights).shape != (K, E):
            raise ValueError(f"Performance.key_weights must be ({K}, {E}), got {np.asarray(self.key_weights).shape}")
        q = np.asarray(self.pose_times, np.float64)
        if len(q) < 2 or not np.all(np.diff(q) > 0):
            raise ValueError("Performance.pose_times must hold >= 2 strictly increasing times")
        for nm in ("key_angles", "key_translation"):
            if np.asarray(getattr(self, nm)).shape != (len(q), 3):
                raise ValueError(f"Performance.{nm} must be ({len(q)}, 3)")
        if self.duration <= 0 or self.fps <= 0:
            raise ValueError("Performance.duration and fps must be positive")
        if not 0 <= self.neutral_frame < max(self.n_frames, 1):
            raise ValueError(f"Performance.neutral_frame {self.neutral_frame} outside 0..{self.n_frames - 1}")

    @property
    def n_frames(self) -> int:
        return max(1, int(round(self.duration * self.fps)))

    def frame_time(self, f: int) -> float:
        """Seconds at which frame f is sampled (f / fps)."""
        return float(f) / self.fps

    @functools.cached_property
    def _interp(self):
        t = np.asarray(self.key_times, np.float64)
        q = np.asarray(self.pose_times, np.float64)
        return (PchipInterpolator(t, np.asarray(self.key_weights, np.float64), axis=0, extrapolate=False),
                PchipInterpolator(q, np.asarray(self.key_angles, np.float64), axis=0, extrapolate=False),
                PchipInterpolator(q, np.asarray(self.key_translation, np.float64), axis=0, extrapolate=False))

    def _clamp(self, t) -> np.ndarray:
        return np.clip(np.asarray(t, np.float64), self.key_times[0], self.key_times[-1])

    def _clamp_pose(self, t) -> np.ndarray:
        return np.clip(np.asarray(t, np.float64), self.pose_times[0], self.pose_times[-1])

    def weights_at(self, t: float) -> np.ndarray:
        """Expression weights float32 (E,) at time t (seconds; clamped to the keyed range)."""
        return np.clip(self._interp[0](self._clamp(t)), 0.0, 1.0).astype(np.float32)

    def angles_at(self, t: float) -> np.ndarray:
        """Head (yaw, pitch, roll) float64 (3,) radians at time t."""
        return self._interp[1](self._clamp_pose(t))

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(R float64 (3, 3), t float64 (3,) metres) at time t: x_world = R @ x + t."""
        a = self.angles_at(t)
        return euler_to_matrix(*a), self._interp[2](self._clamp_pose(t))

    def frame_weights(self) -> np.ndarray:
        """float32 (n_frames, E) weights at every frame time."""
        return np.stack([self.weights_at(self.frame_time(f)) for f in range(self.n_frames)])

    def with_frames(self, n_frames: int) -> "Performance":
        """The same curves with ``duration = n_frames / fps`` (keys beyond stay but are not sampled)."""
        return Performance(self.expression_names, self.key_times, self.key_weights, self.pose_times, self.key_angles,
                           self.key_translation, n_frames / self.fps, self.fps,
                           min(self.neutral_frame, n_frames - 1), self.segments)

    # ------------------------------------------------------------ JSON
    def to_json(self) -> dict:
        """A JSON-serialisable dict (floats as Python floats; exact round trip of float64/float32)."""
        return {
            "format": "diffcap.performance/1",
            "expression_names": list(self.expression_names),
            "fps": float(self.fps),
            "duration": float(self.duration),
            "neutral_frame": int(self.neutral_frame),
            "segments": [[s[0], float(s[1]), float(s[2])] for s in self.segments],
            "key_times": [float(x) for x in self.key_times],
            "key_weights": [[float(x) for x in row] for row in np.asarray(self.key_weights, np.float32)],
            "pose_times": [float(x) for x in self.pose_times],
            "key_angles": [[float(x) for x in row] for row in self.key_angles],
            "key_translation": [[float(x) for x in row] for row in self.key_translation],
        }

    @classmethod
    def from_json(cls, d: dict, source: str = "<json>") -> "Performance":
        try:
            return cls(tuple(d["expression_names"]), np.asarray(d["key_times"], np.float64),
                       np.asarray(d["key_weights"], np.float32), np.asarray(d["pose_times"], np.float64),
                       np.asarray(d["key_angles"], np.float64),
                       np.asarray(d["key_translation"], np.float64), float(d["duration"]), float(d["fps"]),
                       int(d["neutral_frame"]), tuple((s[0], float(s[1]), float(s[2])) for s in d.get("segments", [])))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{source}: not a valid performance ({exc})") from None

    def save(self, path: str | os.PathLike) -> None:
        """Write as JSON atomically (deterministic: sorted keys, no timestamps)."""
        write_text(path, json.dumps(self.to_json(), sort_keys=True, indent=1))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Performance":
        try:
            with open(path) as f:
                d = json.load(f)
        except FileNotFoundError:
            raise InputError(f"{path}: performance file not found") from None
        except ValueError as exc:
            raise InputError(f"{path}: corrupt performance JSON ({exc})") from None
        return cls.from_json(d, str(path))
