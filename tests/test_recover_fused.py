"""The compiled Dr.Jit UV merge (diffcap.recover.photometric.fused) against the numpy reference path.

Both paths implement the same math; the fused one uses exact bilinear weights where OpenCV 4's
cv2.remap quantizes them to 1/32 pixel (OpenCV 5.1's does not), and they differ in float summation
order and z-buffer rounding, so the maps agree to a few hundredths of a degree, not bitwise.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from diffcap.recover.photometric import samples as core
from diffcap.recover.photometric import fused
from diffcap.recover.photometric import normals as nrm
from diffcap.recover.photometric import uvmerge as um

PLAIN = core.RecoveryConfig(led_model="point", led_transmission=1.0, diffuse_fresnel=False)
"""the other code path of the kernels (point-LED tables, no group ratio, no exit Fresnel); only
fused-vs-numpy agreement is checked with it, never accuracy (the renders have disk LEDs)"""


def _both(views, mesh, ctx, size=128, **kw):
    lay = um.texel_layout(mesh, size)
    out = {b: um.merge_uv(views, mesh, lay, ctx, um.MergeConfig(size=size, backend=b, **kw)) for b in ("numpy", "drjit")}
    return out["numpy"], out["drjit"]


def _assert_close(a: um.UVMaps, b: um.UVMaps, max_deg: float, rel: float):
    np.testing.assert_array_equal(a.views, b.views)
    ok = a.weight > 0
    np.testing.assert_array_equal(ok, b.weight > 0)
    assert ok.sum() > 1000
    np.testing.assert_allclose(b.weight, a.weight, rtol=1e-4, atol=1e-6)
    for f in ("normal", "normal_specular"):
        x, y = getattr(a, f)[ok], getattr(b, f)[ok]
        m = np.linalg.norm(x, axis=-1) > 0.5
        assert nrm.angle_deg(x[m], y[m]).max() < max_deg, f
    for c in range(3):
        assert nrm.angle_deg(a.normal_diffuse[ok][:, c], b.normal_diffuse[ok][:, c]).max() < max_deg
    # the tangent-space normals: over the texels the maps were grown into too (dilation)
    g = np.linalg.norm(a.normal_tangent, axis=-1) > 0.5
    np.testing.assert_array_equal(g, np.linalg.norm(b.normal_tangent, axis=-1) > 0.5)
    assert nrm.angle_deg(a.normal_tangent[g], b.normal_tangent[g]).max() < max_deg
    np.testing.assert_allclose(b.albedo[ok], a.albedo[ok], rtol=rel, atol=1e-6)
    np.testing.assert_allclose(b.specular[ok], a.specular[ok], rtol=rel, atol=1e-4 * float(a.specular.max()))
    for f in ("albedo", "specular", "normal", "normal_diffuse"):  # zero outside the recovered (and grown) texels
        assert not np.any(getattr(b, f)[np.linalg.norm(a.normal_tangent, axis=-1) < 0.5])


def _recovery(name: str) -> core.RecoveryConfig:
    """'plain' (PLAIN), 'default' (the RecoveryConfig defaults) or 'diffuse_mean' (the defaults with the
    channel-mean output normal of the eval presets), all with the uniform specular model, no shadow rays."""
    rc = PLAIN if name == "plain" else core.RecoveryConfig()
    if name == "diffuse_mean":
        rc = replace(rc, normal_source="diffuse_mean")
    return replace(rc, specular_model="uniform", shadowing=False)


@pytest.mark.parametrize("recovery", ["plain", "default", "diffuse_mean"])
def test_fused_matches_numpy_on_sphere(sphere_views, dome, recovery):
    """Three high-speed views of a rendered sphere; 'default' adds the group ratio and the analyzer's exit
    Fresnel; 'diffuse_mean' takes the output normal (and every channel's albedo) from the channel mean."""
    mesh, views = sphere_views
    rc = _recovery(recovery)
    a, b = _both(views, mesh, core.Context.build(dome, rc))
    _assert_close(a, b, max_deg=0.2, rel=2e-3)
    if recovery == "default":  # and the fused maps meet the recovery target themselves (numpy: 0.25 deg)
        lay = um.texel_layout(mesh, 128)
        surf = um.texel_surface(mesh, lay)
        ok = b.weight.reshape(-1)[lay.index] > 0
        e = nrm.angle_deg(b.normal_diffuse.reshape(-1, 3, 3)[lay.index][ok][:, 1], nrm.normalize(surf.position[ok]))
        assert e.mean() < 0.5


def test_fused_matches_numpy_with_distortion_and_options(sphere_views, dome):
    """Lens distortion (the kernel's OpenCV model vs cv2.projectPoints), blend normals, no near field, 3 iterations."""
    mesh, views = sphere_views
    dist = np.array([-0.08, 0.03, 4e-4, -3e-4, 0.01])
    views = [(replace(c, dist=dist), x, y) for c, x, y in views]
    rc = replace(core.RecoveryConfig(), normal_source="blend", iterations=3, specular_model="uniform", shadowing=False)
    a, b = _both(views, mesh, core.Context.build(dome, rc), view_power=1.5, zbuffer_scale=0.5)
    _assert_close(a, b, max_deg=0.2, rel=2e-3)
    a, b = _both(views, mesh, core.Context.build(dome, replace(rc, near_field=False, normal_source="specular")))
    _assert_close(a, b, max_deg=0.2, rel=2e-3)


def test_zbuffer_matches_rasterizer(dome):
    """Same coverage pixel for pixel and the same depth as performer.raster.rasterize on the head."""
    from diffcap.performer.facemodel import load_face_model
    from diffcap.performer.raster import rasterize

    mesh = load_face_model("builtin").neutral_mesh()
    for cam in dome.cameras_of("high_speed")[:2]:
        cam = cam.scaled(1 / 8)
        xy, z = um.project(cam, mesh.positions)
        F = mesh.faces[(z[mesh.faces] > 1e-3).all(1)]
        r = rasterize(xy[F], cam.height, cam.width, depth=-z[F])
        cov = r.tri >= 0
        zr = np.einsum("hwk,hwk->hw", r.bary, z[F][np.maximum(r.tri, 0)])
        zb = fused.zbuffer(xy, z, F, cam.height, cam.width)
        np.testing.assert_array_equal(np.isfinite(zb), cov)
        assert cov.sum() > 500
        np.testing.assert_allclose(zb[cov], zr[cov], atol=1e-5)


def test_backend_setting():
    with pytest.raises(ValueError, match="backend"):
        um.MergeConfig(backend="cuda")
    assert um.use_fused("drjit")
    assert um.use_fused(um.MergeConfig().backend)  # the default runs the compiled path where it can
    assert not um.use_fused("numpy")


def test_without_llvm_16_auto_falls_back_and_drjit_names_the_fix(monkeypatch):
    """Only LLVM 14/15 on the machine: 'auto' takes the numpy path, 'drjit' is refused with the fix."""
    from diffcap.core import mitsuba_env
    from diffcap.core.errors import EnvironmentProblem

    monkeypatch.setattr(mitsuba_env, "find_libllvm", lambda: [mitsuba_env.LLVMInfo("/usr/lib/libLLVM-15.so", 15)])
    assert not fused.available()
    assert not um.use_fused(um.MergeConfig().backend)
    with pytest.raises(EnvironmentProblem, match="libllvm19"):
        um.use_fused("drjit")


def test_drjit_refuses_a_recovery_the_kernels_do_not_implement(dome, tmp_path, capsys):
    """An explicit 'drjit' for the dome specular model with shadow rays (photometric_head) is one line and exit
    code 2 before the run folder exists; 'auto' takes it (on numpy), and photometric_paper runs on the kernels."""
    from diffcap.cli import main
    from diffcap.core.errors import ConfigError
    from diffcap.recover.cli import load_eval_preset

    out = tmp_path / "rec"
    assert main(["recover", "photometric", str(tmp_path / "capture"), "--geometry", str(tmp_path / "geo"),
                 "--out", str(out), "--preset", "photometric_head", "--set", "merge.backend='drjit'"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for part in ('merge.backend = "drjit"', "recovery.specular_model = 'dome'", "recovery.shadowing = true",
                 "recovery.pattern_fit = true", '"auto"', '"numpy"'):
        assert part in err[0], (part, err[0])
    assert not out.exists()
    assert load_eval_preset("photometric_head", ["merge.backend='auto'"])[0].merge.backend == "auto"
    assert load_eval_preset("photometric_paper", ["merge.backend='drjit'"])[0].merge.backend == "drjit"
    with pytest.raises(ConfigError, match=r"implement recovery.pattern_fit = true; set"):  # only what is asked for
        load_eval_preset("photometric_paper", ["merge.backend='drjit'", "recovery.pattern_fit=true"])
    # and the entry points themselves never fall back silently: merge_uv before it reads any view
    with pytest.raises(ConfigError, match="recovery.shadowing = true"):
        um.merge_uv([], None, None, core.Context.build(dome, replace(PLAIN, specular_model="uniform")),
                    um.MergeConfig(backend="drjit"))


def test_fused_rejects_mismatched_stacks(sphere_views, dome):
    mesh, views = sphere_views
    cam, cross, par = views[0]
    lay = um.texel_layout(mesh, 64)
    with pytest.raises(ValueError, match=cam.name):
        um.merge_uv([(cam, cross[:, :-1], par[:, :-1])], mesh, lay, core.Context.build(dome, replace(PLAIN, specular_model="uniform", shadowing=False)),
                    um.MergeConfig(size=64, backend="drjit"))


@pytest.mark.parametrize("recovery", ["plain", "default", "diffuse_mean"])
def test_fused_image_recovery_matches_numpy(sphere_views, dome, recovery):
    """Per-camera (image-space) recovery: same pixels, maps within the tables' interpolation difference."""
    from diffcap.recover.photometric.pipeline import recover_image, surface_image

    mesh, views = sphere_views
    rc = _recovery(recovery)
    ctx = core.Context.build(dome, rc)
    cam, cross, par = views[1]
    pos, mask = surface_image(cam, mesh)
    a = recover_image(cam, cross, par, pos, mask, ctx, backend="numpy")
    b = recover_image(cam, cross, par, pos, mask, ctx, backend="drjit")
    assert set(a) == set(b) and mask.sum() > 1000
    for k in a:
        assert a[k].shape == b[k].shape and b[k].dtype == np.float32, k
        assert not np.any(b[k][~mask]), k  # zero outside the mask
    m = mask & (np.linalg.norm(a["normal"], axis=-1) > 0.5)
    for k in ("normal", "normal_specular", "normal_diffuse_r", "normal_diffuse_g", "normal_diffuse_b"):
        assert nrm.angle_deg(a[k][m], b[k][m]).max() < 0.2, k
    for k in ("diffuse_full", "specular_full", "spec_conf"):
        # spec_conf with diffuse_mean: the group ratio is looked up at the channel-mean normal, and the
        # confidence's smoothstep of S/D amplifies the tables' interpolation difference (cv2.remap's 1/32
        # pixel weights) on the ramp: 4.7e-6 at most measured on this sphere, so an absolute 1e-5 there
        atol = 1e-5 if (k == "spec_conf" and recovery == "diffuse_mean") else 1e-6 * float(np.abs(a[k]).max())
        np.testing.assert_allclose(b[k][m], a[k][m], rtol=1e-4, atol=atol)
    for k in ("albedo", "specular"):
        np.testing.assert_allclose(b[k][m], a[k][m], rtol=2e-3, atol=1e-4 * float(np.abs(a[k]).max()))


def test_surface_image_matches_rasterizer(dome):
    """The position image of the built-in head: same covered pixels, same points (ties on shared edges aside)."""
    from diffcap.performer.facemodel import load_face_model
    from diffcap.recover.photometric.pipeline import surface_image

    mesh = load_face_model("builtin").neutral_mesh()
    cam = dome.cameras_of("high_speed")[1].scaled(1 / 8)
    pa, ma = surface_image(cam, mesh, backend="numpy")
    pb, mb = surface_image(cam, mesh, backend="drjit")
    np.testing.assert_array_equal(ma, mb)
    assert ma.sum() > 1000
    np.testing.assert_allclose(pb[ma], pa[ma], atol=1e-6)
    assert not np.any(pb[~mb])


@pytest.mark.parametrize("channels", [1, 3, 7, 16])
def test_table_lookup_packets_give_the_per_channel_values(channels):
    """A table lookup loads each bilinear corner's whole (padded) cell at once; its values are bit
    for bit those of one gather per channel and corner, and match a float64 bilinear of the table
    (replicated border) at the unit vectors' octahedral coordinates."""
    if not fused.available():
        pytest.skip("no Dr.Jit LLVM backend")
    dr, llvm = fused._jit()
    rng = np.random.default_rng(channels)
    G = 16
    table = rng.random((G, G, channels), dtype=np.float32)
    n = rng.normal(size=(500, 3))
    n[:7] = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [1, 1, 1], [-1, 1, -1], [1e-3, 0, -1]]  # centre, corners, edges
    n = (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
    N = llvm.Array3f(*[llvm.Float(n[:, i]) for i in range(3)])
    tab = fused._Table(llvm, table)
    got = np.stack([v.numpy() for v in tab.lookup(dr, llvm, N)], -1)

    # one gather per channel and corner, from the unpadded table (the layout before packets)
    flat = llvm.Float(table.ravel())
    xa, xb, ya, yb, fx, fy = fused._bilinear_taps(dr, llvm, *fused._oct_coords(dr, N, G), G, G)
    per = []
    for c in range(channels):
        q = [dr.gather(llvm.Float, flat, i * channels + c) for i in (ya * G + xa, ya * G + xb, yb * G + xa, yb * G + xb)]
        per.append(dr.lerp(dr.lerp(q[0], q[1], fx), dr.lerp(q[2], q[3], fx), fy).numpy())
    np.testing.assert_array_equal(got, np.stack(per, -1))

    o = (nrm.oct_encode(n).astype(np.float64) * 0.5 + 0.5) * G - 0.5
    x0, y0 = np.floor(o[:, 0]), np.floor(o[:, 1])
    ax, ay = (o[:, 0] - x0)[:, None], (o[:, 1] - y0)[:, None]
    cl = lambda v: np.clip(v, 0, G - 1).astype(int)  # noqa: E731
    t = table.astype(np.float64)
    ref = ((1 - ay) * ((1 - ax) * t[cl(y0), cl(x0)] + ax * t[cl(y0), cl(x0 + 1)])
           + ay * ((1 - ax) * t[cl(y0 + 1), cl(x0)] + ax * t[cl(y0 + 1), cl(x0 + 1)]))
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6)

    sub = (0, channels - 1)
    np.testing.assert_array_equal(np.stack([v.numpy() for v in tab.lookup(dr, llvm, N, channels=sub)], -1), got[:, sub])
    one = tab.lookup(dr, llvm, llvm.Array3f(0.0, 0.0, 1.0))  # a single (literal) normal
    np.testing.assert_allclose(np.array([v.numpy()[0] for v in one]), ref[0], rtol=0, atol=2e-6)
