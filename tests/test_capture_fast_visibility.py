"""The fast renderer's per-vertex LED visibility cache (``visibility`` = 'time' / 'frame',
diffcap/capture/visibility.py): read at the time it was built, it reproduces the shadows of the
per-sample shadow rays; built elsewhere, it does not; a content without meshes keeps the rays.

Its error on the performer's head, against rays and a high-spp reference: docs/CAPTURE_SPEED.md.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from diffcap.capture.content import SceneContent, mesh_content, sphere_content
from diffcap.capture.materials import SurfaceMaterial
from diffcap.core import mitsuba_env
from diffcap.stage.config import SubframeSpec
from diffcap.stage.dome import load_dome
from diffcap.testing.scenes import uv_sphere

GREY = SurfaceMaterial(albedo=(0.5, 0.5, 0.5), specular=1.0, roughness=0.3)
SPECS = [SubframeSpec("full", "both"), SubframeSpec("gx", "lat")]


def _scene(occluder_x: float) -> SceneContent:
    """A sphere (r = 10 cm) and a smaller one (r = 4 cm) 1 cm above its front, which shadows part of it."""
    big = mesh_content(uv_sphere(0.1, 24, 48), GREY).shapes[0]
    small = mesh_content(uv_sphere(0.04, 12, 24, center=(occluder_x, 0.12, 0.09)), GREY).shapes[0]
    return SceneContent((dataclasses.replace(big, name="big"), dataclasses.replace(small, name="small")))


@pytest.fixture(scope="module")
def setup():
    mitsuba_env.init("rgb")
    dome = load_dome("fastage_small")
    return dome, dome.camera("hs00").scaled(64 / 4096)


def _err(a, b, m):
    return float(np.sqrt(np.mean((a[m] - b[m]) ** 2)) / np.mean(b[m]))


def _lum(res, k):
    return (res["diffuse"][k] + res["specular"][k]).mean(axis=-1)


def test_cache_reproduces_the_shadow_rays(setup):
    """Same samples, cache built at the render's time vs shadow rays: the difference is below a
    quarter of the shadows' own effect (the image with every cluster visible, the bits all set) and
    below 3% relative RMSE (measured 0.7-0.8%, shadows 11-12%: vertex resolution, cluster centres).
    A cache of the occluder elsewhere (8 cm to the side) misses the shadows: above both bounds."""
    from diffcap.capture.fast import FastRenderer
    from diffcap.capture.visibility import VertexVisibility

    dome, cam = setup
    here, there = _scene(0.0), _scene(0.08)
    r = FastRenderer(dome, cam, here, spp=4, seed=2, led_sampling="unit")
    rays = r.render(SPECS, gt=True)
    m = (rays["gt"]["alpha"] > 0.999) & (rays["gt"]["part"] == 1)   # the big sphere
    r.cache_visibility()
    vv = r.visibility
    cached = r.render(SPECS)
    r.visibility = VertexVisibility(vv.words | np.uint32(0xFFFFFFFF), vv.W, vv.faces, vv.face_base, vv.n_clusters)
    unshadowed = r.render(SPECS)
    r.set_content(there)
    r.cache_visibility()
    r.set_content(here)
    stale = r.render(SPECS)
    for k in rays["diffuse"]:
        ref = _lum(rays, k)
        shadow = _err(_lum(unshadowed, k), ref, m)
        e, e_stale = _err(_lum(cached, k), ref, m), _err(_lum(stale, k), ref, m)
        assert shadow > 0.05, (k, shadow)  # the occluder's shadows matter
        assert e < 0.25 * shadow and e < 0.03, (k, e, shadow)
        assert e_stale > 0.25 * shadow and e_stale > 0.03, (k, e_stale, shadow)


def test_no_mesh_keeps_the_rays(setup):
    """An analytic sphere has no vertices: no cache, the images stay those of the shadow rays."""
    from diffcap.capture.fast import FastRenderer

    dome, cam = setup
    r = FastRenderer(dome, cam, sphere_content(GREY), spp=2, led_sampling="unit")
    a = r.render(SPECS)
    r.cache_visibility()
    assert r.visibility is None
    b = r.render(SPECS)
    for k in a["diffuse"]:
        assert a["diffuse"][k].tobytes() == b["diffuse"][k].tobytes()
