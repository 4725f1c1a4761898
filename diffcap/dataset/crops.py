"""Aligned face crops rendered with Mitsuba (the ground-truth switch's stand-in for capture images).

Pure scene-building functions (numpy in, Mitsuba scene dict out), plus crop cameras aligned by
projecting fixed landmark vertices (also the asset renderer's crop and novel-view cameras).
The caller sets the variant (``diffcap.core.mitsuba_env.init("rgb")``); Mitsuba is imported lazily.

Shading model: a diffuse BSDF with the albedo texture (linear RGB) on the whole mesh, lit by a few
point lights (stored with the training set, ``lights.json``), ``direct`` integrator, box pixel
filter, black background. :func:`render_crops` renders each light on its own, all with the same seed
(so the same pixel samples), and sums the images: Mitsuba's ``direct`` picks one emitter per sample,
so a render of all the lights at once left black pixels at low spp where every sample drew a light
hidden from that point, and put a binomial factor on every pixel lit by only some of the lights
(tests/test_dataset_build.py's two-light sphere at 4 spp: 7.5 % of its one-light pixels black, median
error 49 %; now 0 and 0.7 %). With point lights the only noise left is the pixel footprint's. It is not the asset's: the stage-3 render loss renders the whole PBR
stack with the capture's skin material (``diffcap.asset.render_loss``), so on a ground-truth set
it compares that against these diffuse crops (no specular lobe, no normal map in them).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..stage.cameras import Camera
from .layout import PointLight

CROP_NEAR_CLIP = 0.01
"""near clip plane of crop and novel-view cameras, metres"""
DEFAULT_LIGHTS = (PointLight((0.35, 0.3, 0.6), (0.5, 0.5, 0.5)), PointLight((-0.45, 0.1, 0.5), (0.3, 0.3, 0.3)))


def look_at_camera(centre: np.ndarray, target: np.ndarray, fov_deg: float, size: int,
                   up: Sequence[float] = (0.0, 1.0, 0.0)) -> Camera:
    """An OpenCV camera at ``centre`` looking at ``target`` with vertical/horizontal field of view
    ``fov_deg`` on a square ``size`` x ``size`` image (principal point at the image centre)."""
    c, tgt, upv = (np.asarray(a, np.float64) for a in (centre, target, up))
    z = tgt - c
    z /= np.linalg.norm(z)
    x = np.cross(-upv, z)  # OpenCV: x right, y down
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    return Camera.pinhole(K, R, -R @ c, size, size)


def aligned_crop_camera(cam_centre: np.ndarray, landmarks: np.ndarray, extent: float, size: int) -> Camera:
    """Crop camera of a fixed stage camera at ``cam_centre``: rotated to look at the landmarks'
    centroid and zoomed so that ``extent`` metres at that distance span the crop. This equals a
    rotation-only homography of the fixed camera's image, i.e. an aligned crop of it.

    Args:
        cam_centre: float (3,) stage camera centre, world metres.
        landmarks: float (M, 3) world positions of the fixed landmark vertices this frame.
        extent: crop side in metres at the landmark centroid.
        size: crop side in pixels.
    """
    centroid = np.asarray(landmarks, np.float64).mean(axis=0)
    dist = np.linalg.norm(centroid - np.asarray(cam_centre, np.float64))
    fov = 2 * np.degrees(np.arctan(0.5 * extent / dist))
    return look_at_camera(cam_centre, centroid, fov, size)


def face_mesh(positions: np.ndarray, faces: np.ndarray, uv: np.ndarray, albedo: np.ndarray, name: str = "face",
              normals: np.ndarray | None = None):
    """A Mitsuba mesh with smooth vertex normals and a diffuse albedo bitmap.

    Args:
        positions: float32 (N, 3) world metres (one UV per vertex: split seams first, e.g.
            ``Mesh.render_arrays``; weld for vertex gradients, see docs/MITSUBA_FINDINGS.md).
        faces: int (F, 3); uv: float32 (N, 2) OBJ convention (v up); albedo: float32 (H, W, 3)
            linear RGB, row 0 at v = 1.
        normals: float32 (N, 3) unit vertex normals (e.g. ``Mesh.render_arrays``' normals of the
            unsplit mesh: no shading seams). Without them Mitsuba recomputes the normals, with an
            atomic scatter-add over faces whose summation order, and so the last bits of the
            normals and of every render, changes from run to run on more than one thread.
    """
    from ..stage.scene import diffuse_texture_bsdf, mesh_object

    return mesh_object(name, positions, faces, uv, normals, diffuse_texture_bsdf(albedo))


def scene_dict(mesh, cam: Camera | Sequence[Camera], lights: Sequence, spp: int = 16, rgba: bool = False,
               integrator: dict | None = None) -> dict:
    """Scene dict: ``mesh`` (from :func:`face_mesh`) under point ``lights`` (:class:`PointLight` or
    ``point`` :class:`~diffcap.stage.lighting.LightSpec`, e.g. a training set's ``lights()``) seen by ``cam``;
    a sequence of cameras becomes sensors ``sensor000``, ``sensor001``, ... in that order
    (``mi.render(scene, sensor=k)``; docs/MITSUBA_FINDINGS.md)."""
    from ..core.errors import InputError
    from ..stage.scene import sensor_dict

    film = {"pixel_format": "rgba" if rgba else "rgb"}
    d = {"type": "scene", "integrator": integrator or {"type": "direct", "hide_emitters": True}, "face": mesh}
    if isinstance(cam, Camera):
        d["sensor"] = sensor_dict(cam, spp=spp, near_clip=CROP_NEAR_CLIP, film=film)
    else:
        d |= {f"sensor{k:03d}": sensor_dict(c, spp=spp, near_clip=CROP_NEAR_CLIP, film=film) for k, c in enumerate(cam)}
    for k, L in enumerate(lights):
        if getattr(L, "kind", "point") != "point":
            raise InputError(f"the crop renderer lights with point lights only, got a {L.kind!r} light")
        s = float(getattr(L, "scale", 1.0))
        d[f"light{k:02d}"] = {"type": "point", "position": list(map(float, L.position)),
                              "intensity": {"type": "rgb", "value": [s * float(x) for x in L.intensity]}}
    return d


def render_crops(positions: np.ndarray, faces: np.ndarray, uv: np.ndarray, albedo: np.ndarray,
                 cameras: dict[str, Camera], lights: Sequence[PointLight] = DEFAULT_LIGHTS, spp: int = 16,
                 seed: int = 0, normals: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Render one frame from every camera (``normals``: see :func:`face_mesh`; pass them for
    renders that are the same bytes on every run).

    Returns:
        (crops, masks): view id -> float32 (S, S, 3) linear RGB, and -> float32 (S, S) coverage in [0, 1].
    """
    import mitsuba as mi

    mesh = face_mesh(positions, faces, uv, albedo, normals=normals)
    crops, masks = {}, {}
    if not cameras:
        return crops, masks
    for one in [[L] for L in lights] or [[]]:  # one render per light, summed (module docstring)
        # one scene per light holds every camera as its own sensor: a load per light, not per (light, view)
        scene = mi.load_dict(scene_dict(mesh, list(cameras.values()), one, spp, rgba=True), optimize=False)
        for k, vid in enumerate(cameras):
            img = np.array(mi.render(scene, sensor=k, spp=spp, seed=seed * 1009 + k), np.float32)
            crops[vid] = np.ascontiguousarray(img[..., :3]) if vid not in crops else crops[vid] + img[..., :3]
            masks[vid] = np.ascontiguousarray(np.clip(img[..., 3], 0.0, 1.0))  # the same pixel samples for every light
    return crops, masks
