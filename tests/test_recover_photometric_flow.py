"""Optical-flow alignment of the subframes (tracking-frame flow, interpolated in time) on a
moving textured sphere rendered subframe by subframe by the capture's renderer: it must reduce
the recovery error."""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.recover.photometric import flow
from diffcap.validation import sweeps as sw
from diffcap.validation import synthetic as sy


def test_subframe_flow_interpolation():
    from diffcap.stage import load_dome

    dome = load_dome("fastage_small")
    H, W = 4, 5
    tr = {k: np.full((H, W, 2), float(k), np.float32) for k in flow.tracking_slots(dome)}
    d = flow.subframe_flows(tr, dome)
    # displacement grows linearly with the slot index (equal slot spacing), also past the last tracking slot
    for k, dk in enumerate(d):
        assert np.allclose(dk, k, atol=1e-5)


def test_resampling_at_positions_is_the_warp_by_displacement():
    """What recovery does (tracking flows turned into positions once, a slot's positions one
    weighted sum, one remap) reads the same values as warping by the interpolated displacement:
    exactly in the tracking slots, elsewhere within the rounding of float32 coordinates (a few
    units in the last place of the largest coordinate, times the image's largest step between
    neighbouring pixels, 1 for values in [0, 1])."""
    from diffcap.stage import load_dome

    dome = load_dome("fastage")
    rng = np.random.default_rng(3)
    H, W = 48, 1024
    tr = {k: rng.standard_normal((H, W, 2)).astype(np.float32) * 3 for k in flow.tracking_slots(dome)}
    img = rng.random((H, W, 3), dtype=np.float32)
    pos = flow.to_positions({k: v.copy() for k, v in tr.items()})
    tol = 4 * float(np.spacing(np.float32(W)))
    for k in range(dome.subframes_per_frame):
        old = flow.warp(img, flow.slot_displacement(tr, dome, k))
        new = flow.resample(img, flow.slot_positions(pos, dome, k))
        assert new.dtype == np.float32 and new.shape == img.shape
        if k in tr:
            np.testing.assert_array_equal(new, old)
        else:
            assert np.abs(new - old).max() <= tol, (k, np.abs(new - old).max(), tol)
    g = flow.to_gray8(img, 1.3)  # the grey images: one OpenCV pass, the same levels but for rounding
    ref = np.clip(np.sqrt(np.clip(img.mean(-1) * np.float32(1.3), 0, 1)) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    assert np.abs(g.astype(int) - ref).max() <= 1 and (g != ref).mean() < 1e-3
    with pytest.raises(ValueError, match="expected an"):
        flow.channel_mean(img[..., 0])


def test_flow_alignment_reduces_error(mi_rgb):
    from diffcap.stage import load_dome

    dome = load_dome("fastage_small")
    cam = dome.cameras_of("high_speed")[0].scaled(1 / 32)
    mat = sw.sphere_material(albedo=sw.noise_texture(), roughness=0.2)
    r = sy.render_moving(dome, cam, mat, (0.3, 0.0, 0.0))  # 0.3 m/s: 12.5 mm over the interval
    e_none = sw.motion_errors(dome, cam, r, mat, "none")
    e_dis = sw.motion_errors(dome, cam, r, mat, "dis")
    dn, dd = e_none["diffuse_normal_g_deg"]["mean"], e_dis["diffuse_normal_g_deg"]["mean"]
    an, ad = e_none["albedo_rel"]["G"]["mean"], e_dis["albedo_rel"]["G"]["mean"]
    assert dn > 4.0 * dd and dd < 2.5
    assert an > 3.0 * ad and ad < 0.05


def test_unknown_flow_method():
    from diffcap.core.errors import ConfigError
    from diffcap.stage import load_dome

    with pytest.raises(ConfigError, match="unknown method"):
        flow.align_subframes(np.zeros((38, 4, 4, 3), np.float32), load_dome("fastage_small"), "magic")


def test_flow_at_reduced_scale_recovers_a_smooth_displacement():
    """flow.scale: DIS on half-size images, brought back to full size, still measures the motion."""
    import cv2

    from diffcap.core.errors import ConfigError
    from diffcap.recover.photometric import flow as flw

    rng = np.random.default_rng(0)
    H, W = 288, 512
    a = cv2.resize((rng.random((H // 8, W // 8)) * 255).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    a = np.clip(cv2.GaussianBlur(a, (0, 0), 2), 0, 255).astype(np.uint8)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    dx, dy = 2.5 + 1.5 * np.sin(xx / W * 3.1), -1.0 + np.cos(yy / H * 2.0)
    b = cv2.remap(a, xx - dx, yy - dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # a(x) = b(x + d(x))
    inner = (slice(H // 8, -H // 8), slice(W // 8, -W // 8))
    for scale in (1.0, 0.5):
        f = flw.flows_from_gray({0: a, 1: b}, "dis", 0, scale)[1]
        assert f.shape == (H, W, 2)
        epe = np.hypot(f[..., 0] - dx, f[..., 1] - dy)[inner]
        assert epe.mean() < 0.15, (scale, epe.mean())
    still = flw.flows_from_gray({0: a, 1: a}, "dis", 0, 0.5)[1]
    assert np.abs(still[inner]).max() < 0.05
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="flow.scale"):
            flw.flows_from_gray({0: a, 1: b}, "dis", 0, bad)
