"""Pure functions from the dome description to Mitsuba scene dicts.

Mitsuba must already be initialised (``diffcap.core.mitsuba_env.init``); these functions only
build dicts. Shapes of the performer come from the caller (the capture stage) as dict entries.

LED models:
``disk``   each LED is a one-sided disk area emitter of radius ``lights.led_radius`` facing the
           head centre, radiance I / (pi r^2), so its on-axis radiant intensity is I.
``point``  each LED is a point emitter of intensity I (cheaper; no penumbra).

``reference=True`` puts a physical polarizer sheet (Mitsuba ``polarizer`` BSDF on a small
rectangle) 1 cm in front of each lit LED, oriented to transmit along the LED's polarizer axis.
Polarizer sheets only work with ``volpath`` in a polarized variant (docs/MITSUBA_FINDINGS.md), and the
camera's analyzer is applied afterwards to the Stokes image (``stokes`` integrator output).
"""
from __future__ import annotations

import numpy as np

SHEET_OFFSET = 0.01
"""metres between an LED and its polarizer sheet (toward the head centre)"""


def _mi():
    import mitsuba as mi

    if mi.variant() is None:
        raise RuntimeError("Mitsuba variant not set: call diffcap.core.mitsuba_env.init() first")
    return mi


def mesh_object(name: str, positions: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                normals: np.ndarray | None = None, bsdf=None):
    """A ``mi.Mesh`` from arrays with one UV per vertex (split seams first: ``Mesh.render_arrays``).

    Args:
        positions: float (N, 3) world metres; faces: int (F, 3); uv: float (N, 2), OBJ convention
            (v up; Mitsuba receives (u, 1 - v), so texture row 0 is v = 1).
        normals: float (N, 3) unit vertex normals, or None: Mitsuba recomputes them, with an atomic
            scatter-add whose last bits vary from run to run on more than one thread
            (docs/MITSUBA_FINDINGS.md); pass normals for renders that must repeat bit for bit.
        bsdf: a BSDF dict or loaded BSDF object, or None (Mitsuba's default).
    """
    import drjit as dr

    mi = _mi()
    P = np.ascontiguousarray(positions, np.float32)
    F = np.ascontiguousarray(faces, np.uint32)
    UV = np.array(uv, np.float32)
    UV[:, 1] = 1.0 - UV[:, 1]
    m = mi.Mesh(name, vertex_count=len(P), face_count=len(F), has_vertex_normals=True, has_vertex_texcoords=True)
    p = mi.traverse(m)
    p["vertex_positions"] = dr.ravel(mi.Point3f(P.T))
    p["faces"] = dr.ravel(mi.Vector3u(F.T))
    p["vertex_texcoords"] = dr.ravel(mi.Point2f(np.ascontiguousarray(UV.T)))
    if normals is not None:
        p["vertex_normals"] = dr.ravel(mi.Normal3f(np.ascontiguousarray(np.asarray(normals, np.float32).T)))
    p.update()
    if normals is None:
        m.recompute_vertex_normals()
    if bsdf is not None:
        m.set_bsdf(mi.load_dict(bsdf) if isinstance(bsdf, dict) else bsdf)
    return m


def diffuse_texture_bsdf(albedo: np.ndarray) -> dict:
    """A ``diffuse`` BSDF dict reading a linear-RGB float32 (H, W, 3) UV image (row 0 at v = 1), bilinear."""
    mi = _mi()
    return {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(albedo, np.float32)),
                                               "raw": True, "filter_type": "bilinear"}}


def sensor_dict(camera, *, spp: int = 16, film: dict | None = None, sampler: str = "independent",
                seed: int = 0, near_clip: float = 0.05, far_clip: float = 100.0) -> dict:
    """A Mitsuba ``perspective`` sensor for a calibrated :class:`~diffcap.stage.cameras.Camera`.

    The principal point must be at the image centre (((W-1)/2, (H-1)/2) in OpenCV pixels) and the
    pixels square; Mitsuba's film then maps exactly onto the OpenCV pixel grid.
    """
    mi = _mi()
    K = camera.K
    if abs(K[0, 2] - (camera.width - 1) / 2) > 1e-6 or abs(K[1, 2] - (camera.height - 1) / 2) > 1e-6:
        raise ValueError(f"camera {camera.name}: principal point off-centre is not supported by sensor_dict")
    if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0]:
        raise ValueError(f"camera {camera.name}: non-square pixels are not supported by sensor_dict")
    f = {"type": "hdrfilm", "width": int(camera.width), "height": int(camera.height),
         "rfilter": {"type": "box"}, "pixel_format": "rgb"}
    if film:
        f.update(film)
    return {
        "type": "perspective",
        "fov": camera.fov_x_deg,
        "fov_axis": "x",
        "near_clip": near_clip,
        "far_clip": far_clip,
        "to_world": mi.ScalarTransform4f(camera.mitsuba_to_world().tolist()),
        "film": f,
        "sampler": {"type": sampler, "sample_count": int(spp), "seed": int(seed)},
    }


def _frame_up(dome) -> np.ndarray:
    """A per-LED 'up' vector in the tangent plane, orthogonal to the LED's polarizer axis."""
    w = dome.unit_dir[dome.led_unit]
    up = np.cross(w, dome.led_pol_axis)
    return up / np.linalg.norm(up, axis=1, keepdims=True)


def emitter_dicts(dome, intensities: np.ndarray, *, model: str = "disk", reference: bool = False,
                  min_intensity: float = 0.0) -> dict:
    """Scene entries for every LED brighter than ``min_intensity``.

    Args:
        dome: the :class:`~diffcap.stage.dome.Dome`.
        intensities: float (L,) radiant intensity per LED, W/sr (from ``schedule.led_intensities``).
        model: ``disk`` or ``point`` (see module docstring).
        reference: add a polarizer sheet in front of each lit LED.

    Returns:
        ``{"led0123": {...}, "pol0123": {...}, ...}`` keyed by LED index; each emitter's
        ``sampling_weight`` is its intensity, so unlit LEDs are never sampled.
    """
    mi = _mi()
    T = mi.ScalarTransform4f
    intensities = np.asarray(intensities, np.float64)
    if intensities.shape != (dome.n_leds,):
        raise ValueError(f"intensities must have shape ({dome.n_leds},), got {intensities.shape}")
    r = dome.config.lights.led_radius
    ups = _frame_up(dome)
    out = {}
    for i in np.nonzero(intensities > min_intensity)[0]:
        I = float(intensities[i])
        p = dome.led_pos[i]
        up = ups[i]
        if model == "disk":
            L = I / (np.pi * r * r)
            out[f"led{i:04d}"] = {
                "type": "disk",
                "to_world": T().look_at(origin=p.tolist(), target=[0, 0, 0], up=up.tolist()) @ T().scale(r),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [L, L, L]},
                            "sampling_weight": I},
            }
        elif model == "point":
            out[f"led{i:04d}"] = {"type": "point", "position": p.tolist(),
                                   "intensity": {"type": "rgb", "value": [I, I, I]}, "sampling_weight": I}
        else:
            raise ValueError(f"unknown LED model {model!r} (disk, point)")
        if reference:
            q = p + SHEET_OFFSET * dome.led_normal[i]
            # look_at(up=u): theta = 0 transmits along the sheet's horizontal, i.e. orthogonal to u,
            # which is the LED's polarizer axis (docs/MITSUBA_FINDINGS.md).
            out[f"pol{i:04d}"] = {
                "type": "rectangle",
                "to_world": T().look_at(origin=q.tolist(), target=[0, 0, 0], up=up.tolist()) @ T().scale(1.5 * r),
                "bsdf": {"type": "polarizer", "theta": {"type": "spectrum", "value": 0.0}},
            }
    return out


def build_scene(dome, camera, intensities: np.ndarray, shapes: dict, *, reference: bool = False,
                model: str = "disk", integrator: dict | None = None, spp: int = 16, seed: int = 0,
                film: dict | None = None) -> dict:
    """A complete Mitsuba scene dict: performer ``shapes`` + lit LEDs + the camera's sensor.

    The default integrator is ``direct`` (non-reference) or ``stokes`` over ``volpath`` (reference;
    polarized variant required). Load with ``mi.load_dict(d, optimize=False)`` when addressing
    parameters by name (docs/MITSUBA_FINDINGS.md).
    """
    if integrator is None:
        integrator = ({"type": "stokes", "nested": {"type": "volpath", "max_depth": 8}} if reference
                      else {"type": "direct"})
    scene = {"type": "scene", "integrator": integrator,
             "sensor": sensor_dict(camera, spp=spp, seed=seed, film=film)}
    overlap = set(shapes) & {"integrator", "sensor"}
    if overlap:
        raise ValueError(f"shape names clash with scene keys: {overlap}")
    scene.update(shapes)
    scene.update(emitter_dicts(dome, intensities, model=model, reference=reference))
    return scene
