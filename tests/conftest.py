"""Shared fixtures. The Mitsuba variant is set by the fixture a test asks for."""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("DIFFCAP_NO_PROGRESS", "1")
# Small linear solves (template fits) run ~7x slower with multithreaded BLAS on a loaded 2-core box.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def mi_rgb():
    """Mitsuba in the rgb variant (cuda_ad_rgb where a GPU exists, else llvm_ad_rgb)."""
    from diffcap.core import mitsuba_env

    return mitsuba_env.init("rgb")


@pytest.fixture(scope="session")
def dome():
    """The FaStage dome preset (test modules that need another dome define their own ``dome``)."""
    from diffcap.stage import load_dome

    return load_dome("fastage")


SPHERE_ALBEDO = (0.6, 0.45, 0.35)


@pytest.fixture(scope="session")
def sphere_views(mi_rgb, dome):
    """(mesh, views): a 0.1 m UV sphere of albedo SPHERE_ALBEDO, roughness 0.1, rendered by
    diffcap.recover.synthetic from the three high-speed cameras at 1/16 size; views are
    (camera, cross (7, H, W, 3), parallel (7, H, W, 3))."""
    from diffcap.recover import synthetic as sy

    mesh = sy.uv_sphere(0.1, 48, 96)
    views = []
    for c in dome.cameras_of("high_speed"):
        c = c.scaled(1 / 16)
        r = sy.render_view(dome, c, mesh, sy.Material(albedo=SPHERE_ALBEDO, roughness=0.1))
        views.append((c, r["cross"], r["parallel"]))
    return mesh, views
