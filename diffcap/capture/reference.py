"""The REFERENCE renderer: physical polarizer sheets, Stokes output, volpath, a polarized variant.

Slow and noisy (Mitsuba samples one of the lit LEDs per path vertex), but built only from
Mitsuba's own physics: every lit LED is a disk area emitter with a ``polarizer`` sheet in front
(``diffcap.stage.scene.emitter_dicts(reference=True)``), the performer's parts carry
``pplastic`` (+ ``normalmap``) BSDFs (diffcap.capture.materials), the ``stokes`` integrator
over ``volpath`` returns the Stokes image in the sensor frame (S1 > 0 horizontal, S2 > 0 at
+45 deg from image +x toward image up), and the camera's analyzer is applied afterwards:
I(theta) = (S0 + S1 cos 2 theta + S2 sin 2 theta) / 2 (docs/NOTATION.md).

Call ``diffcap.core.mitsuba_env.init("polarized")`` (RGB output, spectral transport) or
``init("mono_polarized")`` (luminance; exact for comparing against the luminance of an RGB
render, see :func:`luminance`) first. Objects of one variant cannot be used in another.
``max_depth = 2`` (the default) is direct light only, as the fast renderer; larger values add
inter-reflections. Normal-mapped materials use ``diffcap_normalmap``
(diffcap.capture.polarized_normalmap), which fixes the Stokes frames of Mitsuba's ``normalmap``.
"""
from __future__ import annotations

import math

import numpy as np

from ..stage.scene import build_scene
from ..stage.schedule import led_intensities
from .content import SceneContent, shape_entries

#: Rec. 709 / sRGB luminance weights used by Mitsuba's mono variants.
LUMINANCE = np.array([0.212671, 0.715160, 0.072169], np.float32)


def _mi():
    import mitsuba as mi

    v = mi.variant()
    if v is None or "polarized" not in v:
        raise RuntimeError(f"the reference renderer needs a polarized variant (mitsuba_env.init('polarized')), not {v}")
    return mi


def luminance(img: np.ndarray) -> np.ndarray:
    """float32 (H, W) luminance of a linear RGB image (H, W, 3) (the mono variants' weights)."""
    return np.asarray(img, np.float32) @ LUMINANCE


def analyzer(S0: np.ndarray, S1: np.ndarray, S2: np.ndarray, theta_deg: float | None) -> np.ndarray:
    """Intensity behind an ideal linear analyzer at ``theta_deg`` (None: no analyzer -> S0)."""
    if theta_deg is None:
        return S0
    t = math.radians(theta_deg)
    return 0.5 * (S0 + S1 * math.cos(2 * t) + S2 * math.sin(2 * t))


def render_reference(dome, camera, content: SceneContent, spec, *, spp: int = 256, seed: int = 0,
                     analyzer_deg: float | None | str = "camera", max_depth: int = 2,
                     components: str = "both", fixed_normalmap: bool = True, subsurface=None,
                     subsurface_parts=("skin", "sphere"), channel: int | None = None) -> dict:
    """Reference image of one lighting condition.

    Args:
        dome, camera: stage and camera (``camera.scaled(s)`` for small images).
        content: the shapes at the exposure time.
        spec: a SubframeSpec (``.pattern``, ``.group``).
        spp: samples per pixel; seed: sampler seed.
        analyzer_deg: ``"camera"`` (its ``polarizer_deg``), an angle, or None (S0).
        max_depth: volpath depth (2 = direct light only).
        components: ``"both"``, ``"diffuse"`` (specular_reflectance 0) or ``"specular"``
            (diffuse_reflectance 0) - the reference for the pure-diffuse/specular buffers.
        fixed_normalmap: normal maps through diffcap.capture.polarized_normalmap (True) or
            Mitsuba's own ``normalmap``, whose Stokes frames are wrong in polarized variants.
        subsurface: a :class:`~diffcap.capture.subsurface.SubsurfaceConfig`: the diffuse light of
            the shapes named in ``subsurface_parts`` is the medium's (index-matched boundary,
            volpath), recorded as depolarized (see diffcap.capture.subsurface); None: Lambertian.
            ``max_depth`` must then allow the random walk (e.g. 128).
        channel: with ``subsurface`` in a mono variant, the RGB channel whose coefficients are used.

    Returns:
        ``{"image": float32 (H, W, C), "S0", "S1", "S2": float32 (H, W, C)}`` with C = 3 (RGB,
        spectral variant) or 1 (mono variant), linear radiance, W/(sr m^2).
    """
    mi = _mi()
    theta = camera.polarizer_deg if analyzer_deg == "camera" else analyzer_deg
    if subsurface is not None and components != "specular":
        kw = dict(spp=spp, seed=seed, analyzer_deg=analyzer_deg, max_depth=max_depth, fixed_normalmap=fixed_normalmap)
        dif = _render_subsurface(dome, camera, content, spec, subsurface, subsurface_parts, channel, theta, **kw)
        if components == "diffuse":
            return dif
        spe = render_reference(dome, camera, content, spec, components="specular", **kw)
        return {k: dif[k] + spe[k] for k in ("image", "S0", "S1", "S2")}
    if components != "both":
        content = _component_only(content, components)
    from .polarized_normalmap import register

    register()
    plugin = "diffcap_normalmap" if fixed_normalmap else "normalmap"
    shapes = shape_entries(content, with_bsdf=True, normalmap_plugin=plugin)
    S0, S1, S2 = _stokes(mi, dome, camera, spec, shapes, spp, seed, max_depth)
    return {"image": analyzer(S0, S1, S2, theta), "S0": S0, "S1": S1, "S2": S2}


def _stokes(mi, dome, camera, spec, shapes: dict, spp: int, seed: int, max_depth: int, rr_depth: int = 5):
    """(S0, S1, S2) float32 (H, W, C) of the LEDs of ``spec`` on the shape entries (stokes + volpath)."""
    integ = {"type": "stokes", "nested": {"type": "volpath", "max_depth": int(max_depth), "rr_depth": int(rr_depth)}}
    d = build_scene(dome, camera, led_intensities(dome, spec), shapes, reference=True, integrator=integ,
                    spp=spp, seed=seed)
    scene = mi.load_dict(d, optimize=False)
    T = np.asarray(mi.render(scene, spp=int(spp), seed=int(seed)), np.float32)
    C = T.shape[-1]
    S0, S1, S2 = T[..., C - 12:C - 9], T[..., C - 9:C - 6], T[..., C - 6:C - 3]
    if "mono" in mi.variant():
        S0, S1, S2 = S0[..., :1], S1[..., :1], S2[..., :1]
    return S0, S1, S2


def _render_subsurface(dome, camera, content: SceneContent, spec, sss, parts, channel, theta, *, spp, seed,
                       analyzer_deg, max_depth, fixed_normalmap) -> dict:
    """The diffuse component with the medium inside the ``parts`` shapes (others: Lambertian, diffuse only).

    The subsurface light is recorded depolarized: image = S0 / 2 behind an analyzer (S0 without);
    ``S1``/``S2`` are Mitsuba's own (its phase functions keep the LED's polarization), so callers
    can see what the medium did to the polarization.
    """
    import tempfile
    from pathlib import Path

    from .subsurface import medium_dict

    mi = _mi()
    from .polarized_normalmap import register

    register()
    plugin = "diffcap_normalmap" if fixed_normalmap else "normalmap"
    diffuse_only = _component_only(content, "diffuse")
    shapes = shape_entries(diffuse_only, with_bsdf=True, normalmap_plugin=plugin)
    medium = medium_dict(sss, channel if "mono" in mi.variant() else None)
    with tempfile.TemporaryDirectory() as tmp:
        for s in content.shapes:
            if s.name not in parts:
                continue
            if s.sphere is not None:
                shapes[s.name] = {**shapes[s.name], "bsdf": {"type": "null"}, "interior": medium}
            else:
                path = Path(tmp) / f"{s.name}.ply"
                shapes[s.name].write_ply(str(path))
                shapes[s.name] = {"type": "ply", "filename": str(path), "bsdf": {"type": "null"}, "interior": medium}
        S0, S1, S2 = _stokes(mi, dome, camera, spec, shapes, spp, seed, max_depth, rr_depth=max_depth)
    image = S0 if theta is None else 0.5 * S0
    return {"image": image, "S0": S0, "S1": S1, "S2": S2}


def _component_only(content: SceneContent, which: str) -> SceneContent:
    from dataclasses import replace

    if which not in ("diffuse", "specular"):
        raise ValueError(f"components must be both, diffuse or specular, not {which!r}")
    shapes = []
    for s in content.shapes:
        m = s.material
        m = replace(m, specular=0.0) if which == "diffuse" else replace(m, albedo=(0.0, 0.0, 0.0))
        shapes.append(replace(s, material=m))
    return SceneContent(tuple(shapes))
