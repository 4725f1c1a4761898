"""Self-shadowing in photometric recovery (diffcap.recover.photometric.visibility).

The shadow rays against closed-form geometry; the shadow-aware diffuse inversion against its own
forward model; and, on the capture's renderer, a sphere shadowed by a second sphere: normals and
albedo of the shadowed pixels with and without the LEDs' visibility.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from diffcap.core.structures import Mesh
from diffcap.recover.photometric import normals as nrm
from diffcap.recover.photometric import samples as core
from diffcap.recover.photometric import specular as spm
from diffcap.recover.photometric.visibility import Occluder, led_visibility


def _merge(a: Mesh, b: Mesh) -> Mesh:
    return Mesh(np.concatenate([a.positions, b.positions]), np.concatenate([a.faces, b.faces + len(a.positions)]),
                np.concatenate([a.uv, b.uv]), np.concatenate([a.face_uv, b.face_uv + len(a.uv)]))


def test_occluder_blocks_exactly_the_rays_through_a_sphere(mi_rgb):
    """Visibility from points on a plane to lights, against a ball: the segment-sphere test in closed form."""
    from diffcap.testing.scenes import uv_sphere

    c, r = np.array([0.0, 0.0, 0.5]), 0.2
    occ = Occluder(uv_sphere(r, 64, 128, center=tuple(c)))
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(-0.5, 0.5, (400, 2)), np.zeros(400)].astype(np.float32)
    N = np.tile(np.float32([0, 0, 1]), (400, 1))
    L = np.c_[rng.uniform(-1, 1, (30, 2)), np.full(30, 1.5)].astype(np.float32)
    vis = occ.visible(P, N, L)
    # closed form: distance from the centre to each segment P -> L, below r = hidden
    d = L[None] - P[:, None]
    t = np.clip(np.einsum("mlk,mlk->ml", c - P[:, None], d) / np.einsum("mlk,mlk->ml", d, d), 0, 1)
    dist = np.linalg.norm(P[:, None] + t[..., None] * d - c, axis=-1)
    clear = np.abs(dist - r) > 2e-3  # the tessellated sphere differs from the ball by < 1 mm
    assert 0.1 < (~vis[clear]).mean() < 0.9
    np.testing.assert_array_equal(vis[clear], (dist > r)[clear])


def test_shadowed_inversion_recovers_its_forward_model(dome):
    """Diffuse patterns summed over the visible LEDs only: the shadow-aware inversion returns the normal
    and the visible irradiance; the visibility-blind one is degrees off."""
    rc = core.RecoveryConfig()
    ctx = core.Context.build(dome, rc)
    leds = ctx.group_leds[0]
    rng = np.random.default_rng(1)
    M = 300
    n = nrm.normalize(rng.normal(size=(M, 3)) * [0.5, 0.5, 0.3] + [0, 0, 1]).astype(np.float32)
    p = rng.uniform(-0.05, 0.05, (M, 3)).astype(np.float32)
    # each point loses the LEDs on one side of a random plane through the dome centre (a cast shadow)
    side = nrm.normalize(rng.normal(size=(M, 3)) * [1, 1, 0.2]).astype(np.float32)
    vis = (np.einsum("lk,mk->ml", leds.pos, side) < 0.6 * float(dome.config.lights.radius)).astype(np.float32)
    val = nrm._lambert_terms(leds.pos, leds.nrm, leds.pol, n, p, rc.led_model, rc.ior)
    I = (val * vis) @ leds.weights / np.pi  # (M, 7) radiance, rho = 1 per channel
    D = {name: np.repeat(I[:, i:i + 1], 3, 1) for i, name in enumerate(core.PATTERNS)}
    hidden_share = 1 - I[:, 0] / ((val @ leds.weights[:, 0]) / np.pi)
    assert np.median(hidden_share) > 0.05
    sh = core._shadowed_diffuse(ctx, vis, p, 3)
    n_vis, T = nrm.diffuse_normals(D, ctx.response, p, rc.iterations, full=True, shadowed=sh)
    n_all = nrm.diffuse_normals(D, ctx.response, p, rc.iterations)
    e_vis = nrm.angle_deg(n_vis[:, 1], n)
    e_all = nrm.angle_deg(n_all[:, 1], n)
    print(f"normal error without visibility {e_all.mean():.2f} deg, with {e_vis.mean():.2f} (p95 {np.percentile(e_vis, 95):.2f})")
    assert e_vis.mean() < 0.5 and np.percentile(e_vis, 95) < 1.2
    assert e_all.mean() > 5 * e_vis.mean() + 1.0
    rel = np.abs(T[:, 1] / I[:, 0] - 1)  # the visible irradiance (albedo's denominator); blind, it is off by the share
    print(f"T |rel|: median {np.median(rel):.4f}, mean {rel.mean():.4f}; hidden share median {np.median(hidden_share):.3f}")
    assert np.median(rel) < 0.01 and rel.mean() < 0.1 * hidden_share.mean()


def test_group_response_visibility_masks_leds(dome):
    """All-visible equals no mask; hiding every LED gives no specular; hiding half removes its share."""
    leds = spm.dome_leds(dome, "lon")
    n = np.float32([[0, 0, 1], [0.3, 0, 0.954]])
    v = nrm.normalize(np.float32([[0, 0.2, 1], [0, 0, 1]]))
    p = np.zeros((2, 3), np.float32)
    base = spm.group_response(leds, n, v, p, None, 0.35, 1.4)
    ones = np.ones((2, len(leds.pos)), np.float32)
    np.testing.assert_array_equal(spm.group_response(leds, n, v, p, None, 0.35, 1.4, visible=ones), base)
    assert not spm.group_response(leds, n, v, p, None, 0.35, 1.4, visible=0 * ones).any()
    half = (leds.pos[:, 0] > 0).astype(np.float32)[None].repeat(2, 0)
    a = spm.group_response(leds, n, v, p, None, 0.35, 1.4, visible=half)
    b = spm.group_response(leds, n, v, p, None, 0.35, 1.4, visible=1 - half)
    np.testing.assert_allclose(a + b, base, rtol=1e-5, atol=1e-9)


@pytest.fixture(scope="module")
def shadowed_sphere(mi_rgb, dome):
    """A 0.1 m sphere with a 0.07 m sphere beside it (its shadow on the first), seen by the frontal
    high-speed camera at 1/32 size through the capture's renderer (diffcap.capture.fast)."""
    from diffcap.capture.materials import SurfaceMaterial
    from diffcap.testing.scenes import uv_sphere
    from diffcap.validation import synthetic as sy

    mesh = _merge(uv_sphere(0.1, 48, 96), uv_sphere(0.07, 32, 64, center=(0.15, 0.08, 0.04)))
    mat = SurfaceMaterial(albedo=(0.6, 0.45, 0.35), specular=1.0, roughness=0.3, ior=1.4)
    cam = dome.cameras_of("high_speed")[0].scaled(1 / 32)
    return mesh, cam, sy.render_view(dome, cam, mesh, mat)


def test_shadowing_fixes_normals_and_albedo_in_a_cast_shadow(shadowed_sphere, dome):
    """Rendered by the production renderer: on the main sphere's pixels that miss more than 2 % of their
    irradiance, the shadow rays bring the diffuse normals and the albedo back to the unshadowed accuracy."""
    from diffcap.recover.photometric.pipeline import recover_image, surface_image

    mesh, cam, r = shadowed_sphere
    pos, mask, nn = surface_image(cam, mesh, normals=True)
    main = mask & (r["mask"] > 0.5) & (np.linalg.norm(pos, axis=-1) < 0.1005)
    ctx = core.Context.build(dome, core.RecoveryConfig())
    est = {s: recover_image(cam, r["cross"], r["parallel"], pos, main, ctx, "numpy", mesh if s else None, nn)
           for s in (True, False)}
    P, N = pos[main], nn[main]
    vis = led_visibility(Occluder(mesh), ctx.group_leds, P, N)[0]
    leds = ctx.group_leds[0]
    val = nrm._lambert_terms(leds.pos, leds.nrm, leds.pol, r["normal"][main], P, "disk", 1.4) @ np.diag(leds.weights[:, 0])
    share = 1 - (val * vis).sum(1) / np.maximum(val.sum(1), 1e-20)
    sh = share > 0.02
    assert sh.sum() > 100 and (~sh).sum() > 100
    e = {s: nrm.angle_deg(est[s]["normal_diffuse_g"][main], r["normal"][main]) for s in est}
    a = {s: np.abs(est[s]["albedo"][main][:, 1] / r["albedo"][main][:, 1] - 1) for s in est}
    print(f"shadowed pixels: {sh.sum()}, normal {e[False][sh].mean():.2f} -> {e[True][sh].mean():.2f} deg, "
          f"albedo |rel| {a[False][sh].mean():.3f} -> {a[True][sh].mean():.3f}; unshadowed {e[False][~sh].mean():.2f} -> "
          f"{e[True][~sh].mean():.2f} deg")
    assert e[False][sh].mean() > 3 * e[True][sh].mean()
    assert e[True][sh].mean() < 1.5 * e[True][~sh].mean() + 0.5
    assert a[True][sh].mean() < 0.5 * a[False][sh].mean()
    # and the (nearly) unshadowed pixels lose nothing
    assert e[True][~sh].mean() < e[False][~sh].mean() + 0.02
