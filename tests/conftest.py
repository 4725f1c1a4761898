"""Shared fixtures. The Mitsuba variant is set by the fixture a test asks for."""
from __future__ import annotations

import os

import pytest

import diffcap  # noqa: F401  caps torch's CPU kernels at AVX2 before a test runs one (diffcap/core/numerics.py)

os.environ.setdefault("DIFFCAP_NO_PROGRESS", "1")
# Small linear solves (template fits) run ~7x slower with multithreaded BLAS on a loaded 2-core box.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _face_model_for_tests() -> None:
    """Without the ICT Face Model beside the clone (../shared/ict-facekit) or $DIFFCAP_ICT_PATH, the
    tests (and the CLI runs they start) use the built-in head, as ``diffcap demo`` does."""
    from pathlib import Path

    from diffcap.performer.facemodel import resolve_model_path

    p = resolve_model_path(None)
    if p != "builtin" and not (Path(p) / "generic_neutral_mesh.obj").is_file():
        os.environ["DIFFCAP_ICT_PATH"] = "builtin"
        print(f"tests: no ICT Face Model at {p}; using the built-in head")
        return False
    return p != "builtin"


HAVE_ICT = _face_model_for_tests()


@pytest.fixture(scope="session")
def ict_model():
    """The ICT Face Model; tests of the ICT files themselves (vertex counts, regions) need it."""
    if not HAVE_ICT:
        pytest.skip("the ICT Face Model is not beside the clone (../shared/ict-facekit) nor at $DIFFCAP_ICT_PATH")
    from diffcap.performer.facemodel import load_face_model

    return load_face_model()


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
    """(mesh, views): a 0.1 m UV sphere of albedo SPHERE_ALBEDO, rho_s 1, roughness 0.1, IOR 1.4,
    rendered by the capture's renderer (diffcap.capture.fast via diffcap.validation.synthetic:
    disk LEDs behind polarizers, Fresnel coat, the cameras' analyzers; one ray per pixel centre)
    from the three high-speed cameras at 1/16 size; views are (camera, cross (7, H, W, 3),
    parallel (7, H, W, 3))."""
    from diffcap.capture.materials import SurfaceMaterial
    from diffcap.testing.scenes import uv_sphere
    from diffcap.validation import synthetic as sy

    mesh = uv_sphere(0.1, 48, 96)
    mat = SurfaceMaterial(albedo=SPHERE_ALBEDO, specular=1.0, roughness=0.1, ior=1.4)
    views = []
    for c in dome.cameras_of("high_speed"):
        c = c.scaled(1 / 16)
        r = sy.render_view(dome, c, mesh, mat)
        views.append((c, r["cross"], r["parallel"]))
    return mesh, views
