"""Mitsuba renders of application results from a chosen view and lighting (torch-free).

Everything goes through THE asset renderer (:mod:`diffcap.asset.renderer`): the full PBR stack
(albedo, specular, roughness, tangent-space normal) as the capture's skin material, under one
:class:`~diffcap.asset.renderer.LightSpec`, seen by an orbit camera around the head. Meshes are
in the head frame (the asset ignores pose). The caller sets an RGB variant
(``diffcap.core.mitsuba_env.init("rgb")``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..asset import renderer
from ..capture.content import SceneContent, ShapeSpec
from ..capture.materials import part_materials
from ..core.structures import Mesh, PBRMaps


@dataclass(frozen=True)
class ViewConfig:
    """Camera and lighting of a render."""

    azimuth: float = 20.0
    """Camera azimuth around +y, degrees (0 = in front, +z)."""
    elevation: float = 5.0
    """Camera elevation, degrees."""
    distance: float = 0.5
    """Camera distance from the mesh's bounding-box centre, metres."""
    fov: float = 30.0
    """Field of view, degrees."""
    size: int = 256
    """Image side, pixels."""
    spp: int = 32
    """Samples per pixel."""
    light: Literal["point", "area", "envmap"] = "area"
    """Light kind (asset renderer); envmap uses ``envmap``."""
    light_position: list[float] = field(default_factory=lambda: [0.3, 0.4, 0.8])
    """point / area light position, metres."""
    light_intensity: float = 6.0
    """point: W/sr per channel; area: radiance W/(sr m^2) per channel."""
    envmap: str = ""
    """An HDR lat-long EXR for light = envmap."""


def light_of(view: ViewConfig) -> renderer.LightSpec:
    i = float(view.light_intensity)
    return renderer.LightSpec(view.light, position=tuple(float(x) for x in view.light_position), intensity=(i, i, i),
                              path=view.envmap)


def mesh_content(mesh: Mesh, maps: PBRMaps, name: str = "skin") -> SceneContent:
    """A mesh (split at UV seams, smooth normals of the unsplit mesh) with ``maps`` as the skin material."""
    P, F, UV, N, _ = mesh.render_arrays()
    return SceneContent((ShapeSpec(name, part_materials(maps, ("skin",))["skin"], P, F, UV, N),))


def render_mesh(mesh: Mesh, maps: PBRMaps, view: ViewConfig, target: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """Render ``mesh`` (head frame, metres) with ``maps`` -> float32 (size, size, 3) linear
    radiance; the camera looks at ``target`` (default: the mesh's bounding-box centre)."""
    P = mesh.positions.astype(np.float64)
    tgt = 0.5 * (P.min(0) + P.max(0)) if target is None else np.asarray(target, np.float64)
    cam = renderer.orbit_camera(tgt, view.distance, view.azimuth, view.elevation, view.fov, view.size)
    return renderer.render(mesh_content(mesh, maps), cam, light_of(view), spp=view.spp, seed=seed).rgb


def pbr_maps(stack: np.ndarray, roughness: np.ndarray) -> PBRMaps:
    """A (H, W, 7) texture stack (albedo, normal, specular) + roughness (H, W) -> PBRMaps
    (albedo and specular clipped at 0, normals unit)."""
    n = stack[..., 3:6] / np.maximum(np.linalg.norm(stack[..., 3:6], axis=-1, keepdims=True), 1e-8)
    f = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return PBRMaps(f(np.clip(stack[..., :3], 0, None)), f(np.clip(stack[..., 6], 0, None)), f(roughness), f(n))
