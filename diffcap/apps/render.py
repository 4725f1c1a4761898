"""Mitsuba renders of application results from a chosen view and lighting (torch-free).

Goes through the dataset crop renderer's shading model (:func:`diffcap.dataset.crops.render_crops`:
diffuse albedo texture, point lights, ``direct`` integrator); the caller sets the variant
(``diffcap.core.mitsuba_env.init("rgb")``). Meshes are in the head frame (the asset ignores pose),
so the camera orbits the head-frame origin.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.structures import Mesh
from ..dataset import crops
from ..dataset.layout import PointLight


@dataclass(frozen=True)
class ViewConfig:
    """Camera and lighting of a render."""

    azimuth: float = 20.0
    """Camera azimuth around +y, degrees (0 = in front, +z)."""
    elevation: float = 5.0
    """Camera elevation, degrees."""
    distance: float = 0.5
    """Camera distance from the target, metres."""
    fov: float = 30.0
    """Vertical field of view, degrees."""
    size: int = 256
    """Image side, pixels."""
    spp: int = 16
    """Samples per pixel."""
    light_azimuth: float = 0.0
    """Rotation of the crop renderer's default two point lights around +y, degrees."""
    light_scale: float = 1.0
    """Intensity factor of the lights."""


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def lights_of(view: ViewConfig) -> list[PointLight]:
    R = _rot_y(view.light_azimuth)
    return [PointLight(tuple(R @ np.asarray(L.position)), tuple(view.light_scale * np.asarray(L.intensity)))
            for L in crops.DEFAULT_LIGHTS]


def render_mesh(mesh: Mesh, albedo: np.ndarray, view: ViewConfig, target: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """Render ``mesh`` (head frame, metres) with ``albedo`` float32 (H, W, 3) linear RGB ->
    float32 (size, size, 3) linear RGB; the camera looks at ``target`` (default: the mesh's
    bounding-box centre)."""
    P = mesh.positions.astype(np.float64)
    tgt = 0.5 * (P.min(0) + P.max(0)) if target is None else np.asarray(target, np.float64)
    a, e = np.radians(view.azimuth), np.radians(view.elevation)
    c = tgt + view.distance * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    cam = crops.look_at_camera(c, tgt, view.fov, view.size)
    Pr, Fr, UV, N, _ = mesh.render_arrays()
    img, _ = crops.render_crops(Pr, Fr, UV, np.ascontiguousarray(albedo, np.float32), {"v": cam}, lights_of(view),
                                spp=view.spp, seed=seed, normals=N)
    return img["v"]
