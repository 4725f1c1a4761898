"""Per-frame rigid head pose relative to the neutral frame, and the pose-free geometry.

The pose of frame f is the rigid motion that best maps the neutral frame's rigid vertices onto
frame f's (Kabsch / Umeyama without scale, ``x_f = R x_neutral + t``), over the model's rigid
vertex set (ICT ``idx_to_rigid_verts``, the skull; vertices that any expression shape moves by
more than ``max_expression_motion`` are dropped, which removes the eye-socket rims). The
pose-free geometry of frame f is ``R^T (x_f - t)``: the expression alone, in the neutral
frame's head frame.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from ...core.errors import InputError


@functools.lru_cache(maxsize=8)
def _sets_from(folder: str) -> dict:
    p = Path(folder) / "vertex_indices.json"
    if not p.is_file():
        return {}
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: unreadable vertex_indices.json ({exc})") from None
    out = {}
    for key, name in (("idx_to_rigid_verts", "rigid"), ("idx_to_fitting_verts", "fitting"),
                      ("idx_to_landmark_verts", "landmarks")):
        if key in d:
            out[name] = np.unique(np.asarray(d[key], np.int64)) if name != "landmarks" else np.asarray(d[key], np.int64)
    return out


def model_vertex_sets(model) -> dict[str, np.ndarray]:
    """Vertex id sets of the model: ``rigid``, ``fitting``, ``landmarks`` when its folder has
    ``vertex_indices.json`` (ICT), else ``{}``."""
    src = getattr(model, "source", "builtin")
    if not src or src == "builtin":
        return {}
    return dict(_sets_from(str(src)))


def rigid_vertices(model, max_expression_motion: float = 0.0005) -> np.ndarray:
    """int64 rigid vertex ids: the model's rigid set (or, lacking one, the vertices no expression
    moves), minus those an expression shape moves more than ``max_expression_motion`` metres."""
    motion = np.linalg.norm(model.expression_basis, axis=2).max(axis=0) if model.n_expressions else np.zeros(model.n_vertices)
    sets = model_vertex_sets(model)
    base = sets.get("rigid", np.arange(model.n_vertices))
    keep = base[motion[base] <= max_expression_motion]
    if len(keep) < 3:
        raise InputError(f"face model {model.name}: fewer than 3 rigid vertices below "
                         f"{max_expression_motion * 1000:.2f} mm of expression motion")
    return keep


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion (R float64 (3, 3), t float64 (3,)) with ``dst ~ R src + t``.

    Args:
        src, dst: float (P, 3) corresponding points; weights: float (P,) or None.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise InputError(f"kabsch: need matching (P >= 3, 3) arrays, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def head_pose(frame_positions: np.ndarray, neutral_positions: np.ndarray, rigid: np.ndarray):
    """Pose (R, t) of a frame relative to the neutral frame, from vertex ids ``rigid``."""
    return kabsch(neutral_positions[rigid], frame_positions[rigid])


def pose_free(positions: np.ndarray, pose) -> np.ndarray:
    """``R^T (x - t)`` for float (N, 3) positions: float32 (N, 3) in the neutral head frame."""
    R, t = pose
    return ((np.asarray(positions, np.float64) - np.asarray(t, np.float64)) @ np.asarray(R, np.float64)).astype(np.float32)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the relative rotation Ra^T Rb, degrees (atan2 form: exact near 0)."""
    M = np.asarray(Ra, np.float64).T @ np.asarray(Rb, np.float64)
    s = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    c = 0.5 * (np.trace(M) - 1.0)
    return float(np.degrees(np.arctan2(s, c)))


def pose_error(R_est, t_est, pose, neutral_pose) -> dict:
    """Rotation (deg) and translation (mm) error of a recovered pose ``x = R_est x_neutral + t_est``
    relative to the neutral frame; the true relative pose is ``P_f P_neutral^-1`` of the absolute
    poses ``pose``, ``neutral_pose`` (R (3, 3), t (3,) metres)."""
    R0, t0 = (np.asarray(a, np.float64) for a in neutral_pose)
    Rf, tf = (np.asarray(a, np.float64) for a in pose)
    Rrel = Rf @ R0.T
    trel = tf - Rrel @ t0
    return {"rot_err_deg": rotation_angle_deg(Rrel, np.asarray(R_est, np.float64)),
            "trans_err_mm": float(np.linalg.norm(trel - np.asarray(t_est, np.float64)) * 1e3),
            "rot_true_deg": rotation_angle_deg(np.eye(3), Rrel)}
