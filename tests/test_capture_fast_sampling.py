"""The fast renderer's faster path (``led_sampling="unit"``): lane compaction is exact, unit
sampling is the exact LED sum when a pixel's samples cover each cluster once, stratified pixel
samples fill their strata, and the capture config switches between the two paths.

Speed and error on whole frames: benchmarks/bench_capture.py --frame (not a test).
"""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.capture.content import sphere_content
from diffcap.capture.materials import SurfaceMaterial
from diffcap.core import mitsuba_env
from diffcap.stage.config import SubframeSpec
from diffcap.stage.dome import load_dome

GREY = SurfaceMaterial(albedo=(0.5, 0.5, 0.5), specular=1.0, roughness=0.2)
# basis mode (affine patterns, > 8 conditions) and rows mode (OLAT) both go through the loop
SPECS = [SubframeSpec(p, g) for p in ("full", "gx", "gyc", "gz") for g in ("lat", "lon")] + [
    SubframeSpec("full", "both"), SubframeSpec("olat:7", "lon")]


@pytest.fixture(scope="module")
def dome():
    return load_dome("fastage_small")


def _cam(dome, width=48):
    return dome.camera("hs00").scaled(width / 4096)


def test_compaction_is_bitwise_exact(dome):
    """Shading only the samples that hit a surface gives the same images and buffers, bit for bit."""
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    cam = _cam(dome)
    out = [FastRenderer(dome, cam, sphere_content(GREY, radius=0.1), spp=3, compact=c).render(SPECS, gt=True)
           for c in (False, True)]
    assert 0.05 < out[0]["gt"]["alpha"].mean() < 0.95  # background lanes exist and are skipped
    for part in ("diffuse", "specular"):
        for k in out[0][part]:
            np.testing.assert_array_equal(out[0][part][k], out[1][part][k], err_msg=f"{part} {k}")
    for name in out[0]["gt"]:
        np.testing.assert_array_equal(out[0]["gt"][name], out[1]["gt"][name], err_msg=name)


def test_unit_sampling_covering_each_cluster_is_the_exact_sum(dome):
    """At pixel centres with spp = cluster size (3 LEDs per unit and group), sample s takes member
    (s + o + j) mod 3: every LED once, weight 3, mean over 3 = the full LED sum (float rounding);
    with 2 samples some LED is missed or doubled, so the same comparison fails (the test can fail)."""
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    assert dome.config.lights.leds_per_unit == 6 and len(dome.config.lights.groups) == 2
    cam = _cam(dome)
    content = sphere_content(GREY, radius=0.1)
    exact = FastRenderer(dome, cam, content, spp=1, pixel_centres=True).render(SPECS)
    unit = {spp: FastRenderer(dome, cam, content, spp=spp, pixel_centres=True, led_sampling="unit", seed=5).render(SPECS)
            for spp in (2, 3)}
    worst2 = 0.0
    for part in ("diffuse", "specular"):
        for k, ref in exact[part].items():
            scale = float(ref.max())
            assert scale > 0, (part, k)
            np.testing.assert_allclose(unit[3][part][k], ref, rtol=1e-4, atol=1e-5 * scale, err_msg=f"{part} {k}")
            worst2 = max(worst2, float(np.abs(unit[2][part][k] - ref).max()) / scale)
    assert worst2 > 1e-3  # measured 0.075: two samples per pixel do not cover the clusters


def test_stratified_samples_fill_their_strata(dome):
    """Sample s of a pixel lies in cell (s mod a, s div a) of the pixel's a x b grid."""
    mi = mitsuba_env.init("rgb")
    import drjit as dr

    from diffcap.capture.fast import FastRenderer
    from diffcap.capture.sampling import strata as _strata

    assert [_strata(n) for n in (1, 2, 3, 4, 6, 8, 9, 12)] == [(1, 1), (2, 1), (3, 1), (2, 2), (3, 2), (4, 2),
                                                                 (3, 3), (4, 3)]
    cam = _cam(dome, 16)
    for spp in (4, 6):
        r = FastRenderer(dome, cam, sphere_content(GREY), spp=spp, led_sampling="unit")
        ray = r._primary_hits(mi, dr, 0, cam.width * cam.height)
        d = np.asarray(ray.d).T.astype(np.float64) if np.asarray(ray.d).shape[0] == 3 else np.asarray(ray.d)
        c = d @ cam.R.T                                   # camera frame
        x = cam.K[0, 0] * c[:, 0] / c[:, 2] + cam.K[0, 2]
        y = cam.K[1, 1] * c[:, 1] / c[:, 2] + cam.K[1, 2]
        n = np.arange(len(x))
        pix, s = n // spp, n % spp
        fx = x - (pix % cam.width) + 0.5                  # position inside the pixel, [0, 1)
        fy = y - (pix // cam.width) + 0.5
        a, b = _strata(spp)
        eps = 1e-3
        assert np.all(fx >= (s % a) / a - eps) and np.all(fx <= (s % a + 1) / a + eps), spp
        assert np.all(fy >= (s // a) / b - eps) and np.all(fy <= (s // a + 1) / b + eps), spp
        # and they are jittered inside the cell, not at its centre
        assert np.std(fx * a - (s % a)) > 0.2, spp


def test_capture_config_switch():
    """``led_sampling`` is checked by the config loader; the default is the original path."""
    from diffcap.capture.cli import load_capture_config
    from diffcap.capture.config import CaptureConfig
    from diffcap.core.errors import ConfigError

    assert CaptureConfig().led_sampling == "all"
    assert load_capture_config("capture_tiny", ["led_sampling='unit'"]).led_sampling == "unit"
    assert load_capture_config("capture_tiny", ["led_sampling='interleaved'"]).led_sampling == "interleaved"
    with pytest.raises((ConfigError, ValueError), match="led_sampling"):
        load_capture_config("capture_tiny", ["led_sampling='some'"])


def test_unit_path_reuses_its_kernel_across_cameras_and_patterns(dome):
    """Camera, analyzer and LED count enter the ``unit`` kernel as opaque values: a renderer moved to a
    second camera and pattern renders what a fresh renderer of that camera renders, bit for bit."""
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    content = sphere_content(GREY, radius=0.1)
    a, b = _cam(dome), dome.camera("hs01").scaled(48 / 4096)
    first, second = [SubframeSpec("full", "both")], [SubframeSpec("gx", "lat")]
    r = FastRenderer(dome, a, content, spp=2, led_sampling="unit")
    r.render(first)
    r.camera = b
    moved = r.render(second, gt=True)
    fresh = FastRenderer(dome, b, content, spp=2, led_sampling="unit").render(second, gt=True)
    k = ("gx", "lat")
    assert fresh["diffuse"][k].max() > 0
    for part in ("diffuse", "specular"):
        np.testing.assert_array_equal(moved[part][k], fresh[part][k], err_msg=part)
    np.testing.assert_array_equal(moved["gt"]["position"], fresh["gt"]["position"])
