"""Subsurface scattering (diffcap.capture.subsurface): the reference medium and the fast approximation.

- energy: a white furnace (uniform environment of radiance 1, non-absorbing medium behind the
  index-matched boundary) returns radiance 1 (z-test: within 4 standard errors of the pixel
  mean, + 0.2 %; the standard error must be below 0.5 %);
- polarization: Mitsuba's phase functions keep the LED's polarization through the medium
  (measured DoLP of the subsurface light > 0.5), so the reference records that light as
  depolarized; behind an analyzer at 0/45/90/135 deg its image is the same S0 / 2 (Malus: an
  unpolarized beam passes half at every angle), while the specular component follows cos^2;
- the fast approximation (screen-space Burley diffusion) matches the reference's column profile
  of a gradient-lit sphere within 5 % (mean |difference| / mean; measured 3.0 %), and explains it
  better than no diffusion by a factor 1.5 (measured 7.3 % without diffusion).
"""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.capture import content, materials
from diffcap.capture import subsurface as ss
from diffcap.stage.config import SubframeSpec


@pytest.fixture(scope="module")
def small_dome():
    from diffcap.stage.dome import load_dome

    return load_dome("fastage_small")


def _mono():
    from diffcap.core import mitsuba_env

    return mitsuba_env.init("mono_polarized")


def test_profile_is_normalized_and_reflectance_in_range():
    d = 1e-3
    r = np.linspace(0, 40 * d, 200001)
    integral = float(np.trapezoid(2 * np.pi * r * ss.burley_profile(r, d), r))
    assert abs(integral - 1.0) < 2e-3
    A = ss.total_reflectance(ss.SubsurfaceConfig().single_scattering_albedo())
    assert np.all((A > 0) & (A < 1)) and A[0] > A[1] > A[2]  # skin: red scatters furthest
    assert ss.total_reflectance(np.array([1.0]))[0] == pytest.approx(1.0)
    k = ss._kernel(1.5, 8)
    assert k.sum() == pytest.approx(1.0, abs=1e-5) and k[8, 8] == k.max()


def test_screen_space_diffusion_keeps_flat_irradiance_and_blurs_edges():
    cfg = ss.SubsurfaceConfig()
    H, W = 40, 60
    alb = np.full((H, W, 3), 0.5, np.float32)
    skin = np.ones((H, W), bool)
    flat = np.full((H, W, 3), 0.2, np.float32)
    np.testing.assert_allclose(ss.screen_space_diffusion(flat, alb, skin, 1e-3, cfg), flat, rtol=1e-5)
    edge = flat.copy()
    edge[:, W // 2:] = 0.0
    out = ss.screen_space_diffusion(edge, alb, skin, 1e-3, cfg)
    # energy is conserved away from the image border, red spreads further than blue
    assert out[:, 5:-5].sum() == pytest.approx(edge[:, 5:-5].sum(), rel=1e-3)
    assert out[20, W // 2 + 1, 0] > out[20, W // 2 + 1, 2] > 0.0


def test_furnace_conserves_energy(mi_rgb):
    mi = _mono()
    cfg = ss.SubsurfaceConfig(sigma_s_per_mm=(0.02,) * 3, sigma_a_per_mm=(0.0,) * 3)  # albedo 1
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "stokes", "nested": {"type": "volpath", "max_depth": 128, "rr_depth": 128}},
        "obj": {"type": "sphere", "radius": 0.1, "bsdf": {"type": "null"}, "interior": ss.medium_dict(cfg, channel=0)},
        "env": {"type": "constant", "radiance": {"type": "spectrum", "value": 1.0}},
        "sensor": {"type": "perspective", "fov": 12, "to_world": T().look_at(origin=[0, 0, 1], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16}}}, optimize=False)
    S = np.asarray(mi.render(scene, spp=256))
    S0 = S[4:12, 4:12, 1].astype(np.float64)  # inside the sphere's disk
    sem = S0.std() / np.sqrt(S0.size)  # pixels are independent estimates
    assert abs(S0.mean() - 1.0) < 4 * sem + 0.002, (S0.mean(), sem)
    assert sem < 0.005


def test_reference_subsurface_is_depolarized_behind_the_analyzer(mi_rgb, small_dome):
    _mono()
    from diffcap.capture.reference import render_reference

    cam = small_dome.cameras_of("high_speed")[0].scaled(1 / 128)
    mat = materials.SurfaceMaterial(albedo=(0.5, 0.5, 0.5), specular=1.0, roughness=0.35)
    c = content.sphere_content(mat, 0.1)
    spec = SubframeSpec("full", "lon")
    from diffcap.capture.reference import analyzer

    r = render_reference(small_dome, cam, c, spec, analyzer_deg=0.0, spp=8, max_depth=64, subsurface=ss.SubsurfaceConfig(),
                         channel=0, components="diffuse")
    S0, S1, S2 = (r[k][..., 0] for k in ("S0", "S1", "S2"))
    m = S0 > 0.05 * S0.max()
    assert m.sum() > 30
    # Mitsuba's own transport keeps the LED's polarization through the medium (why the reference depolarizes it)
    assert np.hypot(S1[m].sum(), S2[m].sum()) / S0[m].sum() > 0.5
    np.testing.assert_allclose(r["image"][..., 0], 0.5 * S0, rtol=1e-6)
    # the specular component behind analyzers at 0/45/90/135 deg follows Malus' law (I varies with theta)
    sp = render_reference(small_dome, cam, c, spec, analyzer_deg=None, spp=8, components="specular")
    spe = [float(analyzer(sp["S0"], sp["S1"], sp["S2"], a).sum()) for a in (0.0, 45.0, 90.0, 135.0)]
    assert max(spe) > 3 * min(spe)
    assert spe[0] + spe[2] == pytest.approx(spe[1] + spe[3], rel=1e-4)  # both pairs sum to S0


def test_fast_approximation_matches_reference(mi_rgb, small_dome):
    """Gradient-lit (gx, lat) sphere, medium at 1/20 of skin1's coefficients (red d = 18 mm, ~2.7 px at 1/64)."""
    cfg = ss.SubsurfaceConfig(sigma_s_per_mm=tuple(x * 0.05 for x in (0.74, 0.88, 1.01)),
                              sigma_a_per_mm=tuple(x * 0.05 for x in (0.032, 0.17, 0.48)))
    A = ss.total_reflectance(cfg.single_scattering_albedo())
    mat = materials.SurfaceMaterial(albedo=(float(A[0]),) * 3, specular=0.0, roughness=0.35)
    c = content.sphere_content(mat, 0.1)
    spec = SubframeSpec("gx", "lat")
    cam = small_dome.cameras_of("high_speed")[0].scaled(1 / 64)
    _mono()
    from diffcap.capture.reference import render_reference

    ref = render_reference(small_dome, cam, c, spec, spp=64, max_depth=256, components="diffuse", subsurface=cfg,
                           channel=0)["image"][..., 0]
    from diffcap.core import mitsuba_env
    from diffcap.capture.fast import FastRenderer

    mitsuba_env.init("rgb")
    res = FastRenderer(small_dome, cam, c, spp=4).render([spec], gt=True)
    dif, gt = res["diffuse"][("gx", "lat")], res["gt"]
    m = gt["alpha"] > 0.5
    mpp = float(np.median(gt["depth"][m])) / cam.K[0, 0]
    sss = ss.screen_space_diffusion(dif, gt["albedo"], m, mpp, cfg)[..., 0]
    cols = m.any(0)

    def prof(x):
        p = (x * m).sum(0)[cols]
        return p / p.sum()

    pr = prof(ref)
    err_sss = float(np.abs(prof(sss) - pr).mean() / pr.mean())
    err_flat = float(np.abs(prof(dif[..., 0]) - pr).mean() / pr.mean())
    assert err_sss < 0.05
    assert err_flat > 1.5 * err_sss


@pytest.mark.slow
def test_subsurface_sweep_blurs_diffuse_not_specular_normals(mi_rgb):
    """Ma et al. 2007 on the fast renderer: with skin's subsurface scattering (and 4x its mean free path)
    the diffuse normals of a bumpy sphere blur, the specular normals stay within 1.5 deg (measured:
    diffuse G 6.0 -> 9.6 -> 18.4 deg, specular 4.7 -> 4.8 -> 5.9 deg at 1/32 size)."""
    from diffcap.stage.dome import load_dome
    from diffcap.validation.sweeps import subsurface_sweep

    dome = load_dome("fastage")
    rows = subsurface_sweep(dome, dome.cameras_of("high_speed")[0].scaled(1 / 32), (0.0, 1.0, 4.0))
    d = [r["diffuse_normal_r_deg"]["mean"] for r in rows]
    s = [r["specular_normal_deg"]["mean"] for r in rows]
    assert d[0] < d[1] < d[2] and d[2] > 2.0 * d[0]
    assert abs(s[1] - s[0]) < 1.5 and s[2] - s[0] < 0.3 * (d[2] - d[0])
