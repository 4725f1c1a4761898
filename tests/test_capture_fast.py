"""The fast capture renderer: polarization chain, linearity, ground-truth buffers, and agreement
with the reference renderer (physical polarizer sheets, stokes + volpath) on a sphere and the head.

Tolerances (measured values in the comments, fastage_small, 2-core CPU):
- cross/parallel specular energy on a frontal sphere < 2 % (0.86 %).
- gradient + complement = full-on to 1e-5 (float32 rounding; exact by construction).
- fast vs reference: mean |relative difference| on the masked face < 2 % (sphere 1.2-1.3 % at 4096
  reference spp, head ~1.2 % at 8192; both the reference's Monte Carlo noise), means within 0.5 % (0.04-0.2 %).
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from dataclasses import replace

from diffcap.capture.content import SceneContent, content_at, performer_source, sphere_content
from diffcap.capture.materials import SurfaceMaterial
from diffcap.core import mitsuba_env
from diffcap.stage.config import SubframeSpec
from diffcap.stage.dome import load_dome
from diffcap.stage.schedule import subframes

GREY = SurfaceMaterial(albedo=(0.5, 0.5, 0.5), specular=1.0, roughness=0.2)


@pytest.fixture(scope="module")
def dome():
    return load_dome("fastage_small")


@pytest.fixture(scope="module")
def sphere_run(dome):
    """Every schedule condition of a grey pplastic sphere seen by the frontal high-speed camera."""
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    cam = dome.camera("hs00").scaled(64 / 4096)
    r = FastRenderer(dome, cam, sphere_content(GREY, radius=0.1), spp=8)
    res = r.render([s.spec for s in subframes(dome)], gt=True)
    return r, cam, res


@pytest.fixture(scope="module")
def performer_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("perf") / "run"
    subprocess.run([sys.executable, "-m", "diffcap", "synth", "performer", "performer_tiny", "--out", str(out),
                    "--seed", "0", "--frames", ":2"], check=True, capture_output=True)
    return out


def _img(res, pattern, group):
    k = (pattern, group)
    return res["diffuse"][k] + res["specular"][k]


def test_cross_polarized_specular_is_blocked(sphere_run):
    _, cam, res = sphere_run
    assert cam.polarizer_deg == 90.0
    s_cross = res["specular"][("full", "lat")].sum()
    s_par = res["specular"][("full", "lon")].sum()
    assert s_par > 0
    assert s_cross / s_par < 0.02          # measured 0.0086
    d_cross = res["diffuse"][("full", "lat")].sum()
    d_par = res["diffuse"][("full", "lon")].sum()
    assert abs(d_cross / d_par - 1) < 0.02  # diffuse is nearly depolarized (measured 0.8 %)


def test_analyzer_follows_malus(dome):
    """One LED's specular through an analyzer at theta: A + B cos 2theta + C sin 2theta exactly,
    and two orthogonal analyzers add up to the analyzer-free S0."""
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    cam = dome.camera("hs00").scaled(48 / 4096)
    r = FastRenderer(dome, cam, sphere_content(SurfaceMaterial(albedo=(0.3, 0.3, 0.3), roughness=0.3)), spp=2)
    spec = [SubframeSpec("olat:5", "lon")]
    thetas = np.arange(0, 180, 22.5)
    I = np.array([r.render(spec, analyzer_deg=float(t))["specular"][("olat:5", "lon")].sum() for t in thetas])
    D = np.array([r.render(spec, analyzer_deg=float(t))["diffuse"][("olat:5", "lon")].sum() for t in (0.0, 90.0)])
    A = np.stack([np.ones_like(thetas), np.cos(np.radians(2 * thetas)), np.sin(np.radians(2 * thetas))], 1)
    coef, *_ = np.linalg.lstsq(A, I, rcond=None)
    assert np.abs(A @ coef - I).max() < 1e-4 * I.max()
    assert math.hypot(coef[1], coef[2]) > 0.5 * coef[0]        # the specular is strongly polarized
    s0 = r.render(spec, analyzer_deg=None)
    assert abs(I[0] + I[4] - s0["specular"][("olat:5", "lon")].sum()) < 1e-4 * I.max()
    assert abs(D.sum() - s0["diffuse"][("olat:5", "lon")].sum()) < 1e-4 * D.sum()


def test_gradient_plus_complement_is_full(sphere_run):
    _, _, res = sphere_run
    for g in ("lat", "lon"):
        full = _img(res, "full", g)
        for ax in "xyz":
            s = _img(res, f"g{ax}", g) + _img(res, f"g{ax}c", g)
            assert np.abs(s - full).max() <= 1e-5 * full.max()
    both = _img(res, "full", "both")
    assert np.abs(_img(res, "full", "lat") + _img(res, "full", "lon") - both).max() <= 1e-5 * both.max()


def test_basis_accumulation_matches_per_pattern_rows(sphere_run):
    """The 8-term basis used for the whole schedule equals rendering one condition on its own."""
    r, _, res = sphere_run
    for spec in (SubframeSpec("gy", "lat"), SubframeSpec("gzc", "lon")):
        one = r.render([spec])
        k = (spec.pattern, spec.group)
        for comp in ("diffuse", "specular"):
            ref = res[comp][k]
            assert np.abs(one[comp][k] - ref).max() <= 2e-5 * max(ref.max(), 1e-12)


def test_parallel_minus_cross_is_specular(sphere_run):
    """par - cross against the pure-specular ground truth of the parallel image."""
    _, _, res = sphere_run
    alpha = res["gt"]["alpha"]
    m = alpha > 0.999
    diff = (_img(res, "full", "lon") - _img(res, "full", "lat"))[m].sum()
    spec_gt = res["specular"][("full", "lon")][m].sum()
    # diffuse light is weakly polarized by the exit refraction, so par - cross deviates a little
    assert abs(diff / spec_gt - 1) < 0.15   # measured 0.90: the lat light enters the diffuse base 0.8 % better


def test_gt_buffers_consistent(sphere_run, dome):
    r, cam, res = sphere_run
    g = res["gt"]
    inside = g["alpha"] > 0.999
    # depth is z along the optical axis, consistent with the position buffer
    z = (g["position"] - cam.center) @ cam.R[2]
    assert np.abs(z[inside] - g["depth"][inside]).max() < 1e-5
    # sphere of radius 0.1 at the origin: normals are radial, positions on the sphere
    pos = g["position"][inside]
    assert np.abs(np.linalg.norm(pos, axis=1) - 0.1).max() < 1e-3
    n = g["normal"][inside] / np.linalg.norm(g["normal"][inside], axis=1, keepdims=True)
    assert np.abs(n - pos / 0.1).max() < 2e-2
    # coverage: the silhouette of the sphere is a disk of angular radius asin(r / D)
    D = np.linalg.norm(cam.center)
    r_px = cam.K[0, 0] * math.tan(math.asin(0.1 / D))
    assert abs(g["alpha"].sum() / (math.pi * r_px ** 2) - 1) < 0.02
    assert set(np.unique(g["part"]).tolist()) <= {0, 1}
    assert (g["albedo"][inside] == np.float32(0.5)).all() and (g["roughness"][inside] == np.float32(0.2)).all()


def test_mask_matches_mitsuba_alpha(dome, sphere_run):
    """Our coverage against the alpha channel of Mitsuba's own film (same camera, 256 spp)."""
    import mitsuba as mi

    mitsuba_env.init("rgb")
    from diffcap.stage.scene import sensor_dict

    _, cam, res = sphere_run
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
                          "sensor": sensor_dict(cam, spp=256, film={"pixel_format": "rgba"}),
                          "s": {"type": "sphere", "radius": 0.1, "bsdf": {"type": "diffuse"}}})
    a_mi = np.asarray(mi.render(scene, spp=256))[..., 3]
    a = res["gt"]["alpha"]
    assert np.array_equal(a_mi > 0.999, a > 0.999) or np.mean((a_mi > 0.999) != (a > 0.999)) < 0.01
    assert np.abs(a_mi - a).mean() < 0.01
    assert abs(a_mi.sum() - a.sum()) / a.sum() < 0.01


def _agreement(dome, cam, content, specs, fast_spp, ref_spp):
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    res = FastRenderer(dome, cam, content, spp=fast_spp).render(specs, gt=True)  # camera's own analyzer
    m = (res["gt"]["alpha"] > 0.999) & (res["gt"]["part"] == 1)
    mitsuba_env.init("mono_polarized")
    from diffcap.capture.reference import luminance, render_reference

    out = []
    for sp in specs:
        ref = render_reference(dome, cam, content, sp, spp=ref_spp, seed=7)["image"][..., 0]
        fast = luminance(_img(res, sp.pattern, sp.group))
        rel = np.abs(fast[m] - ref[m]) / ref[m]
        out.append((rel.mean(), fast[m].mean() / ref[m].mean()))
    mitsuba_env.init("rgb")
    return out, int(m.sum())


def test_fast_matches_reference_sphere(dome):
    cam = dome.camera("hs00").scaled(48 / 4096)
    mat = SurfaceMaterial(albedo=(0.6, 0.45, 0.35), specular=1.0, roughness=0.25)
    res, n = _agreement(dome, cam, sphere_content(mat), [SubframeSpec("full", "lon"), SubframeSpec("gx", "lat")],
                        64, 4096)
    assert n > 100
    for mean_rel, ratio in res:
        assert mean_rel < 0.02
        assert abs(ratio - 1) < 0.005


def test_fast_matches_reference_machine_vision_s0(dome):
    """A machine-vision camera has no analyzer: fast S0 against the reference's S0."""
    cam = dome.camera("mv11").scaled(1 / 32)
    assert cam.polarizer_deg is None and cam.width == 81
    mat = SurfaceMaterial(albedo=(0.5, 0.5, 0.5), specular=1.0, roughness=0.15)
    res, n = _agreement(dome, cam, sphere_content(mat), [SubframeSpec("full", "both")], 16, 4096)
    assert n > 1000
    for mean_rel, ratio in res:
        assert mean_rel < 0.02
        assert abs(ratio - 1) < 0.005


def test_fast_matches_reference_head(dome, performer_dir):
    from diffcap.performer.run import PerformerRun

    cam = dome.camera("hs00").scaled(48 / 4096)
    content = content_at(performer_source(PerformerRun.open(performer_dir)), 0.0)
    res, n = _agreement(dome, cam, content, [SubframeSpec("full", "lon")], 256, 8192)
    assert n > 200
    for mean_rel, ratio in res:
        assert mean_rel < 0.02
        assert abs(ratio - 1) < 0.005


def test_fast_matches_reference_head_spectral_rgb(dome, performer_dir):
    """RGB (spectral_polarized) reference, per-channel means on the face (~30 s)."""
    from diffcap.performer.run import PerformerRun

    cam = dome.camera("hs00").scaled(96 / 4096)
    content = content_at(performer_source(PerformerRun.open(performer_dir)), 0.0)
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    sp = SubframeSpec("full", "lat")
    res = FastRenderer(dome, cam, content, spp=256).render([sp], gt=True)
    m = (res["gt"]["alpha"] > 0.999) & (res["gt"]["part"] == 1)
    mitsuba_env.init("polarized")
    from diffcap.capture.reference import render_reference

    ref = render_reference(dome, cam, content, sp, spp=8192)["image"]
    fast = _img(res, sp.pattern, sp.group)
    for c in range(3):
        assert abs(fast[..., c][m].mean() / ref[..., c][m].mean() - 1) < 0.01
    mitsuba_env.init("rgb")


def test_analyzer_sign_matches_reference_stokes(dome):
    """S2 (45 deg vs 135 deg) of a single oblique LED's highlight has the reference's sign and size."""
    cam = dome.camera("hs00").scaled(48 / 4096)
    mat = SurfaceMaterial(albedo=(0.0, 0.0, 0.0), specular=1.0, roughness=0.3)
    content = sphere_content(mat)
    w = dome.unit_dir
    u = int(np.argmax(w[:, 0] + w[:, 1] - 2 * np.abs(w[:, 2] - 0.6)))   # upper-left-ish, oblique unit
    sp = SubframeSpec(f"olat:{u}", "lon")
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    r = FastRenderer(dome, cam, content, spp=16)
    k = (sp.pattern, sp.group)
    s2_fast = r.render([sp], analyzer_deg=45.0)["specular"][k].mean(-1) - r.render([sp], analyzer_deg=135.0)["specular"][k].mean(-1)
    s1_fast = r.render([sp], analyzer_deg=0.0)["specular"][k].mean(-1) - r.render([sp], analyzer_deg=90.0)["specular"][k].mean(-1)
    mitsuba_env.init("mono_polarized")
    from diffcap.capture.reference import render_reference

    ref = render_reference(dome, cam, content, sp, spp=1024, analyzer_deg=None)
    mitsuba_env.init("rgb")
    s2_ref, s1_ref = ref["S2"][..., 0].sum(), ref["S1"][..., 0].sum()
    assert abs(s2_fast.sum()) > 0.05 * abs(s1_fast.sum())    # the test scene has a real S2
    assert np.sign(s2_fast.sum()) == np.sign(s2_ref)
    assert abs(s2_fast.sum() / s2_ref - 1) < 0.1
    assert abs(s1_fast.sum() / s1_ref - 1) < 0.1


def _tilted_quad(normal_map):
    from diffcap.capture.content import ShapeSpec

    s = 0.12
    P = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], np.float32)
    F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)      # u along +x, v along +y (OBJ, v up)
    N = np.tile(np.array([[0, 0, 1]], np.float32), (4, 1))
    mat = SurfaceMaterial(albedo=(0.5, 0.5, 0.5), specular=1.0, roughness=0.3, normal=normal_map)
    return SceneContent((ShapeSpec("quad", mat, P, F, UV, N),))


def test_normal_map_frame_matches_reference(dome):
    """A constant tilted tangent-space normal (x along +u, y along +v) under one oblique LED, both
    polarization groups: the fast renderer's normal-map frame, flip and terminator shadowing term
    against the reference (diffcap_normalmap: Mitsuba's normalmap with its Stokes frames fixed).
    Mitsuba's own normalmap leaks specular into the cross-polarized image (its Mueller matrix keeps
    the perturbed frame's Stokes bases); measured fast/reference: 0.06 with it, 1.000 with the fix."""
    nl = np.array([0.45, 0.3, 0.0], np.float32)
    nl[2] = np.sqrt(1 - nl[0] ** 2 - nl[1] ** 2)
    tilted = _tilted_quad(np.broadcast_to(nl, (4, 4, 3)).copy())
    cam = dome.camera("hs00").scaled(48 / 4096)
    u = int(np.argmax(dome.unit_dir @ np.array([0.7, 0.2, 0.68])))      # oblique (~45 deg), not grazing
    specs = [SubframeSpec(f"olat:{u}", "lon"), SubframeSpec(f"olat:{u}", "lat")]
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    res = FastRenderer(dome, cam, tilted, spp=16).render(specs, gt=True)
    flat = FastRenderer(dome, cam, _tilted_quad(None), spp=16).render(specs)
    m = res["gt"]["alpha"] > 0.999
    assert np.abs(res["gt"]["normal"][m] - nl).max() < 1e-4        # world = tangent frame for this quad
    mitsuba_env.init("mono_polarized")
    from diffcap.capture.reference import render_reference

    for sp in specs:
        k = (sp.pattern, sp.group)
        fast = _img(res, *k)[..., 0]
        assert abs(fast[m].mean() / _img(flat, *k)[..., 0][m].mean() - 1) > 0.1   # the map matters
        ref = render_reference(dome, cam, tilted, sp, spp=512, seed=3)["image"][..., 0]
        rel = np.abs(fast[m] - ref[m]) / ref[m]
        assert rel.mean() < 0.02, sp.group
        assert abs(np.median(fast[m] / ref[m]) - 1) < 0.005, sp.group
    sp = specs[1]
    spec_only = SceneContent((replace(tilted.shapes[0], material=replace(tilted.shapes[0].material,
                                                                          albedo=(0.0, 0.0, 0.0))),))
    ref_mi = render_reference(dome, cam, spec_only, sp, spp=256, seed=3, fixed_normalmap=False)["image"][..., 0]
    mitsuba_env.init("rgb")
    cross_fast = FastRenderer(dome, cam, spec_only, spp=16).render([sp])["specular"][(sp.pattern, sp.group)][..., 0]
    assert cross_fast[m].sum() < 0.5 * ref_mi[m].sum()


def test_component_buffers_match_separate_reference_renders(dome):
    """The pure-diffuse / pure-specular layers against reference renders with rho_s = 0 / rho_d = 0."""
    cam = dome.camera("hs00").scaled(48 / 4096)
    content = sphere_content(SurfaceMaterial(albedo=(0.5, 0.5, 0.5), specular=1.0, roughness=0.2))
    sp = SubframeSpec("full", "lon")
    k = (sp.pattern, sp.group)
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    res = FastRenderer(dome, cam, content, spp=16).render([sp], gt=True)
    m = res["gt"]["alpha"] > 0.999
    mitsuba_env.init("mono_polarized")
    from diffcap.capture.reference import luminance, render_reference

    for comp in ("diffuse", "specular"):
        ref = render_reference(dome, cam, content, sp, spp=2048, seed=11, components=comp)["image"][..., 0]
        fast = luminance(res[comp][k])
        assert abs(fast[m].sum() / ref[m].sum() - 1) < 0.015, comp
    mitsuba_env.init("rgb")


def test_pixel_centres_and_point_leds(dome):
    """The validation options: one ray through each pixel centre, and isotropic point LEDs (the
    disk LED's image divided by its emission cosine toward the point)."""
    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    cam = dome.camera("hs00").scaled(48 / 4096)
    spec = SubframeSpec("olat:5", "lon")
    out = {}
    for model in ("disk", "point"):
        r = FastRenderer(dome, cam, sphere_content(GREY, radius=0.1), spp=1, pixel_centres=True, led_model=model)
        out[model] = r.render([spec], gt=True)
    gt = out["disk"]["gt"]
    hit = gt["alpha"] == 1.0
    # pixel centres: the hit lies on the sphere, on the ray through the pixel centre
    P = gt["position"][hit].astype(np.float64)
    d = (P - cam.center) / np.linalg.norm(P - cam.center, axis=1, keepdims=True)
    assert hit.sum() > 300
    np.testing.assert_allclose(np.linalg.norm(P, axis=1), 0.1, atol=2e-6)
    assert np.degrees(np.arccos(np.clip(np.einsum("mi,mi->m", d, cam.pixel_rays()[hit]), -1, 1))).max() < 0.01
    # point / disk: a mean of 1 / cos(emission angle) over the unit's lit LEDs, weighted by their
    # disk contributions, so between the smallest and the largest 1 / cos_l, pixel by pixel
    from diffcap.stage.schedule import led_intensities

    k = (spec.pattern, spec.group)
    leds = np.nonzero(led_intensities(dome, spec))[0]
    inv_cos = []
    for j in leds:
        l = dome.led_pos[j][None, :] - P
        l /= np.linalg.norm(l, axis=1, keepdims=True)
        inv_cos.append(1.0 / (-l @ dome.led_normal[j]))
    lo, hi = np.min(inv_cos, axis=0), np.max(inv_cos, axis=0)
    for part in ("diffuse", "specular"):
        a, b = out["disk"][part][k][hit][:, 1], out["point"][part][k][hit][:, 1]
        lit = a > 1e-3 * a.max()
        assert lit.sum() > 50, part
        ratio = b[lit] / a[lit]
        assert np.all(ratio >= lo[lit] * (1 - 1e-5)) and np.all(ratio <= hi[lit] * (1 + 1e-5)), part
        assert ratio.min() > 1 + 1e-4  # cos_l < 1 (measured 1.0004-1.002 here), 10x the bounds' tolerance
    with pytest.raises(ValueError, match="led_model"):
        FastRenderer(dome, cam, sphere_content(GREY), led_model="spot")
