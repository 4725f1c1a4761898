"""Full-on machine-vision views of a mesh, rendered with Mitsuba: the geometry stage's fast test
scenes (``diffcap recover geometry`` itself reads the capture's ``mv/*.exr``, rendered by
diffcap.capture with every LED; this module is ~30x cheaper for 24 views).

The full-on tracking subframe lights every LED of the dome, so a point of the face sees nearly
uniform light from the front hemisphere. It is modelled here as a constant environment emitter
(``constant``) with the ``direct`` integrator: for a Lambertian skin this is nearly noise-free at
low spp (cosine-weighted BSDF sampling matches the integrand) and still has the occlusion
shadows of a real dome. The caller sets the variant (``mitsuba_env.init("rgb")``).

Textures: :func:`procedural_albedo` (from :mod:`.scenes`) makes a skin-coloured albedo with multi-scale blotches and
pores (what gives stereo its texture on a real face).
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from ..core.structures import Mesh
from .scenes import mitsuba_mesh as bsdf_mesh
from .scenes import procedural_albedo  # noqa: F401  (re-exported: the tests' and benchmarks' texture)


def mitsuba_mesh(mesh: Mesh, albedo: np.ndarray, parts: Sequence[str] | None = ("skin",), name: str = "face"):
    """A Mitsuba mesh (seams split, smooth normals of the unsplit mesh) with a diffuse albedo bitmap.

    Args:
        mesh: the mesh (world metres); parts: render parts to keep (None: every face).
        albedo: float32 (H, W, 3) linear RGB UV image, row 0 at v = 1.
    """
    from ..stage.scene import diffuse_texture_bsdf

    keep = [p for p in (parts or ()) if p in mesh.parts] or None
    return bsdf_mesh(mesh, name, diffuse_texture_bsdf(albedo), keep)


def render_views(mesh: Mesh, albedo: np.ndarray, cameras, *, spp: int = 16, radiance: float = 1.0,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Render full-on views of ``mesh`` from stage cameras.

    Args:
        mesh: world-frame mesh; albedo: float32 (H, W, 3) texture.
        cameras: sequence of :class:`~diffcap.stage.cameras.Camera` (V of them, equal sizes).
        spp: samples per pixel; radiance: constant environment radiance.

    Returns:
        images float32 (V, H, W, 3) linear RGB (background 0) and masks float32 (V, H, W) coverage.
    """
    import mitsuba as mi

    from ..stage.scene import sensor_dict

    shape = mitsuba_mesh(mesh, albedo, parts=None)
    imgs, masks = [], []
    for k, cam in enumerate(cameras):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "direct", "hide_emitters": True},
            "sensor": sensor_dict(cam, spp=spp, film={"pixel_format": "rgba"}),
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": [radiance] * 3}},
            "face": shape}, optimize=False)
        img = np.array(mi.render(scene, spp=spp, seed=seed * 7919 + k), np.float32)
        imgs.append(img[..., :3])
        masks.append(np.clip(img[..., 3], 0.0, 1.0))
    return np.stack(imgs), np.stack(masks)
