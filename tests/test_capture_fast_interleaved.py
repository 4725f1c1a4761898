"""The fast renderer's interleaved LED path (``led_sampling="interleaved"``): a pixel's samples fall
in ``split`` classes that share the unit clusters. Its images agree with the exact LED sum (the original
path at high spp) within their own noise, and they are deterministic for a seed.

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
SPECS = [SubframeSpec("full", "both"), SubframeSpec("gx", "lat"), SubframeSpec("gzc", "lon")]


@pytest.fixture(scope="module")
def setup():
    mitsuba_env.init("rgb")
    dome = load_dome("fastage_small")
    return dome, dome.camera("hs00").scaled(64 / 4096), sphere_content(GREY, radius=0.1)


def _images(res):
    return {k: res["diffuse"][k] + res["specular"][k] for k in res["diffuse"]}


@pytest.mark.parametrize("split", [2, 4])
def test_interleaved_agrees_with_the_exact_sum(setup, split):
    """Unbiased: over the P pixels fully covered, the mean of d = interleaved (4 spp, 2 or 4 sample
    classes) - exact (the
    original path, 64 spp) is zero within z = mean(d) / (std(d) / sqrt(P)) < 4 (pixels' estimates
    are independent: jitter and LED choices hash the pixel index; |z| < 4 has a false-alarm rate
    of 6e-5 for a normal z). The same statistic rejects the estimate scaled by 0.97 (a 3% bias),
    so the test can fail."""
    from diffcap.capture.fast import FastRenderer

    dome, cam, content = setup
    ref = FastRenderer(dome, cam, content, spp=64, seed=1, compact=True).render(SPECS, gt=True)
    est = FastRenderer(dome, cam, content, spp=4, seed=0, led_sampling="interleaved", split=split).render(SPECS)
    m = ref["gt"]["alpha"] > 0.999
    assert m.sum() > 300
    for k, r in _images(ref).items():
        e = _images(est)[k]
        for scale, ok in ((1.0, True), (0.97, False)):
            d = (scale * e - r)[m].mean(axis=-1)
            z = d.mean() / (d.std() / np.sqrt(d.size))
            assert (abs(z) < 4.0) == ok, (k, scale, float(z))


def test_interleaved_is_deterministic_for_a_seed(setup):
    """Two renderers with the same seed give the same bytes; another seed gives other bytes."""
    from diffcap.capture.fast import FastRenderer

    dome, cam, content = setup
    a, b, c = (FastRenderer(dome, cam, content, spp=4, seed=s, led_sampling="interleaved").render(SPECS)
               for s in (3, 3, 4))
    for part in ("diffuse", "specular"):
        for k in a[part]:
            assert a[part][k].max() > 0
            assert a[part][k].tobytes() == b[part][k].tobytes(), (part, k)
            assert a[part][k].tobytes() != c[part][k].tobytes(), (part, k)


def test_split_must_divide_spp(setup):
    """A class count that does not divide spp would weight its classes unequally: refused."""
    from diffcap.capture.config import CaptureConfig
    from diffcap.capture.fast import FastRenderer

    dome, cam, content = setup
    with pytest.raises(ValueError, match="led_split must divide spp"):
        FastRenderer(dome, cam, content, spp=4, led_sampling="interleaved", split=3)
    with pytest.raises(ValueError, match="led_split must divide spp"):
        CaptureConfig(spp=3, led_sampling="interleaved")
    assert CaptureConfig(spp=4, led_sampling="interleaved").led_split == 2
