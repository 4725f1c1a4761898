"""The dome specular model (diffcap.recover.photometric.specular) on the production renderer's images.

Skin-like lobe (GGX alpha 0.35, rho_s = 1) on a 0.1 m sphere in the small dome (48 units), seen
by the three high-speed cameras of diffcap.capture.fast at 1/32 size, noise-free, static:

- the model predicts the fast renderer's separated specular (parallel - cross group, through
  the analyzer) per pattern: full-pattern ratio within 3 % (median), gradient direction within 2 deg;
- the specular goals per camera: noise-free, specular normal mean <= 4 deg and specular intensity
  bias within +-5 % on trusted pixels, where the closed forms ('uniform') miss them; through the
  capture's sensor model (shot + read noise, quantization), <= 6 deg, +-10 %, diffuse normals <= 3 deg.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from diffcap.recover.photometric import normals as nrm
from diffcap.recover.photometric import samples as core
from diffcap.recover.photometric import specular as spm
from diffcap.recover.photometric.pipeline import recover_image
from diffcap.validation.sweeps import image_errors

SKIN = dict(albedo=(0.55, 0.4, 0.33), specular=1.0, roughness=0.35)


@pytest.fixture(scope="module")
def small_dome():
    from diffcap.stage.dome import load_dome

    return load_dome("fastage_small")


@pytest.fixture(scope="module")
def skin_views(mi_rgb, small_dome):
    """[(camera, cross, parallel, pure-specular cross, pure-specular parallel, gt)] for the 3 HS cameras."""
    from diffcap.capture import camera_model, content, fast, materials
    from diffcap.capture.camera_model import SensorConfig
    from diffcap.recover.photometric import views as vw

    c = content.sphere_content(materials.SurfaceMaterial(**SKIN), 0.1)
    names = [s.name for s in vw.subframes(small_dome)]
    out = []
    for i, cam in enumerate(small_dome.cameras_of("high_speed")):
        cam = cam.scaled(1 / 32)
        imgs, _, spe = fast.render_subframes(small_dome, cam, c, static=True, spp=1, components=True)
        gt = fast.render_gt(small_dome, cam, c, spp=1, specs=[])
        cross, par = vw.pattern_stacks(np.stack([imgs[n] for n in names]), small_dome)
        s_cross, s_par = vw.pattern_stacks(np.stack([spe[n] for n in names]), small_dome)
        # what the camera records: shot + read noise, quantization (the capture's sensor model, default exposure)
        rec = np.stack([camera_model.record(imgs[n], cam, SensorConfig(), (0, 0, i, k)) for k, n in enumerate(names)])
        n_cross, n_par = vw.pattern_stacks(rec, small_dome)
        out.append((cam, cross, par, s_cross, s_par, gt, n_cross, n_par))
    return out


def _mask(cam, gt):
    v = -cam.pixel_rays()
    return (gt["alpha"] > 0.99) & (np.einsum("hwi,hwi->hw", gt["normal"], v) > 0.1)


def test_dome_model_predicts_the_fast_renderer(skin_views, small_dome):
    from diffcap.recover.photometric.samples import analyzer_axes

    leds = (spm.dome_leds(small_dome, "lat"), spm.dome_leds(small_dome, "lon"))
    for cam, _, _, s_cross, s_par, gt, _, _ in skin_views:
        m = _mask(cam, gt)
        v = -cam.pixel_rays()[m].astype(np.float32)
        n, p = gt["normal"][m].astype(np.float32), gt["position"][m].astype(np.float32)
        pred = spm.separated_response(*leds, n, v, p, analyzer_axes(cam, v), 0.35, 1.4)  # (7, M)
        meas = ((s_par - s_cross)[:, m].mean(-1) / 0.5).astype(np.float32)  # divided by the LED polarizer's 1/2
        lit = pred[0] > 0.2 * np.percentile(pred[0], 90)
        assert lit.mean() > 0.5
        ratio = meas[0][lit] / pred[0][lit]
        assert abs(float(np.median(ratio)) - 1.0) < 0.03, cam.name
        w_m = spm._halfway(meas[:, lit], v[lit], p[lit], small_dome.config.lights.radius)
        w_p = spm._halfway(pred[:, lit], v[lit], p[lit], small_dome.config.lights.radius)
        assert nrm.angle_deg(w_m, w_p).mean() < 2.0, cam.name


@pytest.mark.parametrize("model, noisy", [("dome", False), ("uniform", False), ("dome", True)])
def test_specular_goals_per_camera(skin_views, small_dome, model, noisy):
    """Goals: noise-free <= 4 deg and +-5 %; recorded (noisy) <= 6 deg and +-10 %, diffuse normals <= 3 deg."""
    ctx = core.Context.build(small_dome, replace(core.RecoveryConfig(), alpha_ref=0.35, specular_model=model))
    max_deg, max_bias = (6.0, 0.10) if noisy else (4.0, 0.05)
    for cam, cross, par, _, _, gt, n_cross, n_par in skin_views:
        m = _mask(cam, gt)
        if noisy:
            cross, par = n_cross, n_par
        est = recover_image(cam, cross, par, gt["position"], m, ctx, backend="numpy")
        e = image_errors(est, gt["normal"], m, specular=1.0)
        sn, bias = e["specular_normal_deg"]["mean"], e["specular_rel"]["bias"]
        if model == "dome":
            assert sn <= max_deg and abs(bias) <= max_bias, (cam.name, sn, bias)
            assert e["specular_trusted_fraction"] > 0.25, cam.name
            assert e["diffuse_normal_g_deg"]["mean"] <= 3.0, cam.name
        else:  # the closed forms miss the goals on this lobe and dome (the test can fail)
            assert sn > max_deg or abs(bias) > max_bias, (cam.name, sn, bias)
