"""Small validation scenes (a sphere or a mesh in the dome) rendered by the capture's own renderer.

The images are the production renderer's (:class:`diffcap.capture.fast.FastRenderer`, the one
``diffcap synth capture`` uses): disk LEDs behind linear polarizers, a Fresnel coat, the
camera's analyzer. What a validation scene changes is only what it renders and how it samples
pixels: one ray through each pixel centre (``pixel_centres``), so the images and the
ground-truth buffers (normal, position, albedo) describe exactly the same surface point, and,
for sweeps that isolate the LED model, isotropic point LEDs (``led_model="point"``).
The renderer returns the diffuse and the specular parts apart, so the separated truth is known.

Mitsuba must be initialised with ``mitsuba_env.init("rgb")`` first.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..capture.content import SceneContent, mesh_content, sphere_content
from ..capture.fast import FastRenderer, LedModel, render_subframes, spec_key
from ..capture.materials import SurfaceMaterial
from ..core.structures import Mesh
from ..recover.photometric.samples import PATTERNS
from ..stage.config import SubframeSpec


def photometric_specs(groups=("lat", "lon")) -> list[SubframeSpec]:
    """The 14 photometric (pattern, group) specs, group-major (``PATTERNS`` order within each group)."""
    return [SubframeSpec(p, g) for g in groups for p in PATTERNS]


def scene_content(shape: float | Mesh, mat: SurfaceMaterial, offset=(0.0, 0.0, 0.0)) -> SceneContent:
    """An analytic sphere of radius ``shape`` (metres) centred at ``offset``, or a :class:`Mesh` moved by it."""
    if isinstance(shape, Mesh):
        return mesh_content(shape.with_positions(shape.positions + np.asarray(offset, np.float32)), mat)
    return sphere_content(mat, float(shape), center=offset)


def render_view(dome, camera, shape: float | Mesh, mat: SurfaceMaterial, *, offset=(0.0, 0.0, 0.0),
                spp: int = 1, pixel_centres: bool = True, led_model: LedModel = "disk", seed: int = 0,
                cross_group: str = "lat", parallel_group: str = "lon") -> dict[str, np.ndarray]:
    """The 7 photometric patterns of both polarization groups seen by ``camera``, and the truth.

    Args:
        dome, camera: the stage and one camera (``camera.scaled(s)`` for small images).
        shape: sphere radius (metres) or a world-frame :class:`Mesh`; mat: its material.
        offset: translation of the shape, metres.
        spp, pixel_centres, led_model, seed: :class:`~diffcap.capture.fast.FastRenderer` settings.
        cross_group, parallel_group: which group's patterns form ``cross`` and ``parallel``.

    Returns:
        ``cross``, ``parallel``: float32 (7, H, W, 3) images through the camera's analyzer
        (``PATTERNS`` order); ``diffuse``, ``specular``: float32 (14, H, W, 3) their diffuse and
        specular parts (cross group first); ``normal``, ``position``: float32 (H, W, 3) world
        shading normal and position (metres); ``uv``: (H, W, 2) OBJ convention; ``albedo``:
        (H, W, 3) rho_d; ``mask``: float32 (H, W) coverage.
    """
    specs = photometric_specs((cross_group, parallel_group))
    r = FastRenderer(dome, camera, scene_content(shape, mat, offset), spp=spp, seed=seed, led_model=led_model,
                     pixel_centres=pixel_centres)
    res = r.render(specs, gt=True)
    D = np.stack([res["diffuse"][spec_key(s)] for s in specs])
    S = np.stack([res["specular"][spec_key(s)] for s in specs])
    img = D + S
    gt = res["gt"]
    return {"cross": img[:7], "parallel": img[7:], "diffuse": D, "specular": S, "normal": gt["normal"],
            "position": gt["position"], "uv": gt["uv"], "albedo": gt["albedo"], "mask": gt["alpha"]}


def render_moving(dome, camera, mat: SurfaceMaterial, velocity, radius: float = 0.1, *, spp: int = 1,
                  pixel_centres: bool = True) -> dict[str, np.ndarray]:
    """Every subframe of a sphere moving at ``velocity`` (m/s), each at its own time, and the truth.

    The sphere is at the origin at the machine-vision (reference) slot's time. Returns
    ``images`` float32 (K, H, W, 3) in schedule order and the ground-truth buffers of
    :func:`render_view` at the reference time.
    """
    from ..stage.schedule import subframes

    subs = subframes(dome)
    ref_t = subs[dome.config.timing.machine_vision_slot].time_offset
    v = np.asarray(velocity, np.float64)
    at: Callable[[float], SceneContent] = lambda t: scene_content(radius, mat, tuple(v * (t - ref_t)))  # noqa: E731
    imgs = render_subframes(dome, camera, at, subs, spp=spp, renderer=FastRenderer(
        dome, camera, at(ref_t), spp=spp, pixel_centres=pixel_centres))
    truth = render_view(dome, camera, radius, mat, spp=spp, pixel_centres=pixel_centres)
    return {"images": np.stack([imgs[s.name] for s in subs]).astype(np.float32),
            **{k: truth[k] for k in ("normal", "position", "uv", "albedo", "mask")}}
