"""The geometry pipeline of Sec. 4.2: per frame MVS -> template fit -> head pose -> geometry map,
and its validation against the performer's ground truth.

Sequence order: the neutral frame first (identity coefficients solved with the expression
weights held at zero, the definition of the neutral frame), then every other frame with that
identity fixed, starting from the previous frame's pose and weights (temporal tracking). The
head pose of a frame is the Kabsch motion of the rigid vertices from the neutral frame's fit
(:mod:`diffcap.recover.geometry.pose`); the geometry map stores the pose-free surface (the performer's
convention: head-local positions, metres) over the face tile of the UV atlas.

Validation (:func:`vertex_error`): per-vertex distance to the ground-truth mesh in the same
vertex order over the face region (ICT "narrow face", vertices 0..6705; for other models the
``face`` part), in millimetres; mean and 95th percentile per frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...core.errors import InputError
from ...core.runfolder import progress
from ...core.structures import Mesh
from . import fit as fit_mod
from . import mvs as mvs_mod
from . import pose as pose_mod

ICT_NARROW_FACE = 6706
"""ICT vertices 0..6705 are the narrow face (shared/ict-facekit/NOTES.md)."""


@dataclass(frozen=True)
class GeometryConfig:
    """The geometry stage (eval/geometry_*.toml)."""

    image_scale: float = 1.0
    """Machine-vision images are resampled by this factor before stereo (1 = as given/captured)."""
    views: list[str] = field(default_factory=list)
    """Machine-vision camera names to use (empty = all 24)."""
    geomap_size: int = 256
    """Geometry map side, texels."""
    geomap_region: str = "face"
    """``face``: the face tile of the ICT atlas; ``atlas``: the whole [0, 1]^2 UV square."""
    mvs: mvs_mod.MVSConfig = field(default_factory=mvs_mod.MVSConfig)
    """Stereo matching and fusion."""
    fit: fit_mod.FitConfig = field(default_factory=fit_mod.FitConfig)
    """Template fitting."""
    neutral_iterations: int = 30
    """Fit iterations for the neutral frame (identity); other frames use ``fit.iterations``."""
    rigid_max_motion: float = 0.0005
    """Rigid vertices moved more than this (metres) by any expression are not used for the pose."""


@dataclass(frozen=True)
class FrameGeometry:
    """One recovered frame.

    Fields:
        frame: frame index.
        mesh: the fitted mesh (template topology, world metres, posed).
        R, t: head pose relative to the neutral frame, ``x_world = R x_neutral + t``; float64 (3, 3), (3,).
        pose_free: float32 (N, 3) the surface in the neutral frame's head frame.
        geometry: float32 (S, S, 3) geometry map of the pose-free surface, metres.
        geometry_mask: bool (S, S) texels a triangle covers.
        fit: the :class:`~diffcap.recover.geometry.fit.FitResult`; points: fused cloud size.
    """

    frame: int
    mesh: Mesh
    R: np.ndarray
    t: np.ndarray
    pose_free: np.ndarray
    geometry: np.ndarray
    geometry_mask: np.ndarray
    fit: fit_mod.FitResult
    points: int


def uv_box(model, region: str) -> tuple[float, float, float, float]:
    """UV box of the geometry map for a model and region (``face`` needs the ICT atlas)."""
    from ...performer.facemodel import FACE_UV_BOX

    if region not in ("face", "atlas"):
        raise InputError(f"geomap_region must be 'face' or 'atlas', got {region!r}")
    return FACE_UV_BOX if (region == "face" and model.name == "ict") else (0.0, 0.0, 1.0, 1.0)


def face_region(model) -> np.ndarray:
    """int64 vertex ids of the evaluation face region."""
    if model.name == "ict":
        return np.arange(ICT_NARROW_FACE)
    return model.part_vertices("face") if "face" in model.parts else np.arange(model.n_vertices)


def vertex_error(estimate: np.ndarray, truth: np.ndarray, region: np.ndarray) -> dict[str, float]:
    """Per-vertex error over ``region``: ``{"mean_mm", "p95_mm", "max_mm"}`` for float (N, 3) metres."""
    if estimate.shape != truth.shape:
        raise InputError(f"vertex_error: estimate {estimate.shape} and truth {truth.shape} differ (topology?)")
    e = np.linalg.norm(np.asarray(estimate, np.float64)[region] - np.asarray(truth, np.float64)[region], axis=1) * 1e3
    return {"mean_mm": float(e.mean()), "p95_mm": float(np.percentile(e, 95)), "max_mm": float(e.max())}


def select_cameras(cameras, names: list[str], scale: float):
    """The named machine-vision cameras (all when ``names`` is empty), resampled by ``scale``."""
    if names:
        by = {c.name: c for c in cameras}
        missing = [n for n in names if n not in by]
        if missing:
            raise InputError(f"unknown machine-vision camera(s) {missing}; have {sorted(by)}")
        cameras = [by[n] for n in names]
    return [c.scaled(scale) if scale != 1 else c for c in cameras]


def frame_geometry(frame: int, cloud: mvs_mod.PointCloud, model, template: Mesh, result: fit_mod.FitResult,
                   neutral_positions: np.ndarray, rigid: np.ndarray, cfg: GeometryConfig) -> FrameGeometry:
    """Pose, pose-free surface and geometry map of one fitted frame."""
    from ...performer.geomap import geometry_map

    R, t = pose_mod.head_pose(result.positions, neutral_positions, rigid)
    free = pose_mod.pose_free(result.positions, (R, t))
    mesh = fit_mod.fitted_mesh(template, result)
    # the performer's convention: the face part over the face tile, else the skin over the atlas
    parts = ("face",) if (cfg.geomap_region == "face" and "face" in template.parts) else (
        ("skin",) if "skin" in template.parts else ())
    g, m = geometry_map(template.with_positions(free), cfg.geomap_size, parts, uv_box(model, cfg.geomap_region),
                        return_mask=True)
    return FrameGeometry(frame, mesh, R, t, free, g, m, result, len(cloud))


def recover_sequence(frames, cameras, model, cfg: GeometryConfig = GeometryConfig(), *, neutral: int = 0,
                     neutral_is_neutral: bool = True, identity: np.ndarray | None = None,
                     on_frame=None) -> list[FrameGeometry]:
    """Recover geometry for a sequence.

    Args:
        frames: sequence of (frame index, images float32 (V, H, W, 3), masks float32 (V, H, W)); the
            images may instead be a zero-argument callable returning (images, masks), so that a
            long sequence is read one frame at a time. Images come from ``cameras`` (same order, sizes).
        cameras: V stage cameras matching the images.
        model: the face model (:func:`~diffcap.performer.facemodel.load_face_model`).
        neutral: the frame index of the neutral frame (must be among ``frames``).
        neutral_is_neutral: that frame shows a neutral expression (solve identity with zero
            expression weights); False: solve identity and expression together there.
        identity: known identity coefficients (skip the identity solve) or None.
        on_frame: optional callback ``FrameGeometry -> None`` (streaming writers).

    Returns:
        FrameGeometry per frame, in the input order.
    """
    frames = list(frames)
    if not frames:
        raise InputError("recover_sequence: no frames")
    ids = [f for f, _, _ in frames]
    if neutral not in ids:
        raise InputError(f"neutral frame {neutral} is not among the frames {ids[:10]}...")
    template = model.neutral_mesh()
    rigid = pose_mod.rigid_vertices(model, cfg.rigid_max_motion)
    order = [ids.index(neutral)] + [k for k in range(len(frames)) if ids[k] != neutral]
    out: dict[int, FrameGeometry] = {}
    neutral_pos = None
    prev_pose, prev_w = None, None
    for k in progress(order, desc="recover geometry"):
        f, imgs, msks = frames[k]
        if callable(imgs):
            imgs, msks = imgs()
        cloud = mvs_mod.reconstruct(imgs, msks, cameras, cfg.mvs)
        if neutral_pos is None:
            fcfg = fit_mod.FitConfig(**{**cfg.fit.__dict__, "iterations": cfg.neutral_iterations})
            res = fit_mod.fit_frame(cloud, model, fcfg, identity=identity, fit_identity=identity is None,
                                    fit_expression=not neutral_is_neutral, cameras=cameras)
            identity = res.identity
            neutral_pos = res.positions
        else:
            res = fit_mod.fit_frame(cloud, model, cfg.fit, identity=identity, fit_identity=False,
                                    init_pose=prev_pose, init_weights=prev_w, cameras=cameras)
        prev_pose, prev_w = (res.R, res.t), res.weights
        fg = frame_geometry(f, cloud, model, template, res, neutral_pos, rigid, cfg)
        out[k] = fg
        if on_frame is not None:
            on_frame(fg)
    return [out[k] for k in range(len(frames))]


def error_table(results: list[FrameGeometry], truth: dict[int, np.ndarray], model) -> list[dict]:
    """Per-frame vertex errors vs ground-truth positions ``truth[frame]`` float (N, 3) world metres."""
    region = face_region(model)
    rows = []
    for r in results:
        if r.frame in truth:
            rows.append({"frame": r.frame, **vertex_error(r.mesh.positions, truth[r.frame], region),
                         "points": r.points, "fit_rms_mm": r.fit.rms * 1e3})
    return rows


def pose_errors(results: list[FrameGeometry], truth_pose: dict[int, tuple], neutral_pose) -> list[dict]:
    """Rotation (degrees) and translation (mm) errors of the recovered poses (:func:`pose.pose_error`)."""
    return [{"frame": r.frame, **pose_mod.pose_error(r.R, r.t, truth_pose[r.frame], neutral_pose)}
            for r in results if r.frame in truth_pose]
