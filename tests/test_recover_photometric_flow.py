"""Optical-flow alignment of the subframes (tracking-frame flow, interpolated in time) on a
moving textured sphere rendered subframe by subframe: it must reduce the recovery error."""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.recover import flow, sweeps as sw, synthetic as sy


def test_subframe_flow_interpolation():
    from diffcap.stage import load_dome

    dome = load_dome("fastage_small")
    H, W = 4, 5
    tr = {k: np.full((H, W, 2), float(k), np.float32) for k in flow.tracking_slots(dome)}
    d = flow.subframe_flows(tr, dome)
    # displacement grows linearly with the slot index (equal slot spacing), also past the last tracking slot
    for k, dk in enumerate(d):
        assert np.allclose(dk, k, atol=1e-5)


def test_flow_alignment_reduces_error(mi_rgb):
    from diffcap.stage import load_dome

    dome = load_dome("fastage_small")
    cam = dome.cameras_of("high_speed")[0].scaled(1 / 32)
    mat = sy.Material(albedo=sw.noise_texture(), roughness=0.2)
    r = sw.render_moving(dome, cam, mat, (0.3, 0.0, 0.0))  # 0.3 m/s: 12.5 mm over the interval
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
