"""The FaStage dome as data: units, polarizers, cameras, projection, schedule, timing."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from diffcap.core.errors import ConfigError, InputError
from diffcap.stage.cameras import read_calibration, write_calibration
from diffcap.stage.dome import load_dome
from diffcap.stage.schedule import led_intensities, pattern_values, subframes
from diffcap.stage.config import SubframeSpec


@pytest.fixture(scope="module")
def dome():
    return load_dome("fastage")


def test_units_even_on_front_semidome_facing_centre(dome):
    lc = dome.config.lights
    assert dome.n_units == 146 and dome.n_leds == 146 * 6 and lc.leds_per_unit == 6
    r = np.linalg.norm(dome.unit_pos, axis=1)
    np.testing.assert_allclose(r, lc.radius, rtol=1e-12)
    assert dome.unit_dir[:, 2].min() >= 0.0  # all on the hemisphere the face looks at (+z)
    # each LED emits toward the head centre
    to_c = -dome.led_pos / np.linalg.norm(dome.led_pos, axis=1, keepdims=True)
    assert np.min(np.sum(to_c * dome.led_normal, axis=1)) > np.cos(np.radians(2.0))
    # evenness: nearest-neighbour spacing varies little (Fibonacci lattice: cv ~ 0.014)
    d, _ = cKDTree(dome.unit_pos).query(dome.unit_pos, k=2)
    nn = d[:, 1]
    assert nn.std() / nn.mean() < 0.05 and nn.min() / nn.max() > 0.85
    # the semi-dome is covered: no direction of the front hemisphere (away from its rim, where the
    # lattice ends) is farther from a unit than 0.85 x the spacing
    rng = np.random.default_rng(0)
    v = rng.standard_normal((20000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2])
    v = v[v[:, 2] > 0.15]
    gap, _ = cKDTree(dome.unit_pos).query(v * lc.radius)
    assert gap.max() < 0.85 * nn.mean()  # measured: 0.80, at the lattice start near +z


def test_polarizer_axes_orthogonal_and_tangent(dome):
    per_unit = dome.config.lights.leds_per_unit
    axis = dome.led_pol_axis.reshape(dome.n_units, per_unit, 3)
    group = dome.led_group.reshape(dome.n_units, per_unit)
    w = dome.unit_dir
    assert np.all((group == 0).sum(1) == 3) and np.all((group == 1).sum(1) == 3)
    np.testing.assert_allclose(np.linalg.norm(axis, axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ukc,uc->uk", axis, w), 0.0, atol=1e-12)  # tangent
    a_lat = axis[:, 0]  # LED 0 is in group 0 (lat), LED 1 in group 1 (lon)
    a_lon = axis[:, 1]
    np.testing.assert_allclose(np.sum(a_lat * a_lon, axis=1), 0.0, atol=1e-12)    # orthogonal
    np.testing.assert_allclose(a_lat[:, 1], 0.0, atol=1e-12)                      # latitude: horizontal
    # longitude axis lies in the meridian plane through the pole (+y) and w
    merid_n = np.cross(np.array([0.0, 1.0, 0.0]), w)
    merid_n /= np.linalg.norm(merid_n, axis=1, keepdims=True)
    np.testing.assert_allclose(np.sum(a_lon * merid_n, axis=1), 0.0, atol=1e-12)


def test_cameras_counts_resolutions_and_view_the_head(dome):
    mv, hs = dome.cameras_of("machine_vision"), dome.cameras_of("high_speed")
    assert len(mv) == 24 and len(hs) == 3
    assert {(c.width, c.height, c.fps, c.bit_depth) for c in mv} == {(2592, 2048, 24.0, 8)}
    assert {(c.width, c.height, c.fps, c.bit_depth) for c in hs} == {(4096, 2304, 912.0, 12)}
    assert all(c.polarizer_deg == 90.0 for c in hs) and all(c.polarizer_deg is None for c in mv)
    # 135 mm on a 6.75 um pitch: f = 20000 px
    assert hs[0].K[0, 0] == pytest.approx(135e-3 / 6.75e-6)
    for c in dome.cameras:
        uv = c.project(np.zeros((1, 3)))[0]
        np.testing.assert_allclose(uv, [(c.width - 1) / 2, (c.height - 1) / 2], atol=1e-6)
        # a 16 cm wide, 22 cm tall face around the centre is fully in the frame
        box = np.array([[x, y, 0.0] for x in (-0.08, 0.08) for y in (-0.11, 0.11)])
        p = c.project(box)
        assert np.all(c.to_camera(box)[:, 2] > 0)
        assert np.all((p[:, 0] >= 0) & (p[:, 0] < c.width) & (p[:, 1] >= 0) & (p[:, 1] < c.height)), c.name
    # frontal, left and right high-speed cameras
    yaw = sorted(np.degrees(np.arctan2(c.center[0], c.center[2])).round(6) for c in hs)
    assert yaw == [-40.0, 0.0, 40.0]


def test_opencv_projection_matches_mitsuba_render(dome, mi_rgb):
    """A tiny emissive sphere at a known 3D point: its image centroid within 0.5 px of projectPoints."""
    from diffcap.stage.scene import sensor_dict

    mi = mi_rgb
    X = np.array([0.03, 0.02, 0.01])
    for name in ("mv00", "mv13", "hs01", "hs02"):
        cam = dome.camera(name).scaled(1 / 16)
        scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"}, "sensor": sensor_dict(cam, spp=32),
                              "s": {"type": "sphere", "center": X.tolist(), "radius": 0.004,
                                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1, 1, 1]}}}})
        img = np.array(mi.render(scene))[..., 0]
        j, i = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
        centroid = np.array([(img * j).sum(), (img * i).sum()]) / img.sum()
        err = np.linalg.norm(centroid - cam.project(X[None])[0])
        assert err < 0.5, (name, err)


def test_calibration_round_trip(dome, tmp_path):
    p = write_calibration(dome.cameras, tmp_path / "calib.yml")
    back = read_calibration(p)
    assert [c.name for c in back] == [c.name for c in dome.cameras]
    for a, b in zip(dome.cameras, back):
        np.testing.assert_allclose(b.K, a.K)
        np.testing.assert_allclose(b.R, a.R, atol=1e-15)
        np.testing.assert_allclose(b.t, a.t, atol=1e-15)
        assert (b.width, b.height, b.polarizer_deg) == (a.width, a.height, a.polarizer_deg)
    # readable by plain cv2.FileStorage
    import cv2

    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.getNode("hs00").getNode("K").mat().shape == (3, 3)
    fs.release()
    (tmp_path / "bad.yml").write_text("%YAML:1.0\n---\nfoo: 1\n")
    with pytest.raises(InputError, match="no 'cameras' entry"):
        read_calibration(tmp_path / "bad.yml")


def test_schedule_38_with_both_groups(dome):
    subs = subframes(dome)
    assert len(subs) == 38 == dome.config.timing.high_speed_hz / dome.config.timing.machine_vision_hz
    np.testing.assert_allclose(subs[-1].time_offset + dome.subframe_period, 1 / 24)
    for pat in ("full", "gx", "gy", "gz", "gxc", "gyc", "gzc"):
        for g in ("lat", "lon"):
            assert sum(s.spec.pattern == pat and s.spec.group == g for s in subs) >= 1, (pat, g)
    tracking = [s for s in subs if s.spec.role == "tracking"]
    assert len(tracking) >= 3 and all(s.spec.pattern == "full" and s.spec.group == "both" for s in tracking)
    # tracking slots are spread through the interval
    assert tracking[0].index == 0 and tracking[-1].index >= 30


def test_gradient_plus_complement_is_full_per_led(dome):
    full = led_intensities(dome, SubframeSpec("full", "lat"))
    assert np.all(full[dome.led_group == 1] == 0) and np.all(full[dome.led_group == 0] == 1.0)
    for ax in "xyz":
        g = led_intensities(dome, SubframeSpec(f"g{ax}", "lat"))
        c = led_intensities(dome, SubframeSpec(f"g{ax}c", "lat"))
        np.testing.assert_allclose(g + c, full, atol=1e-15)
    w = dome.unit_dir
    np.testing.assert_allclose(pattern_values("gx", w), (1 + w[:, 0]) / 2)
    assert pattern_values("olat:5", w).sum() == 1.0
    with pytest.raises(ConfigError, match="unknown pattern 'gw'"):
        pattern_values("gw", w)


def test_bad_schedule_rejected():
    with pytest.raises(ConfigError, match="37 subframes but 912 Hz / 24 Hz = 38"):
        sched = [{"pattern": "full", "group": "both", "role": "tracking"}] * 37
        load_dome("fastage", overrides={"schedule": sched})
    with pytest.raises(ConfigError, match="unknown group 'diag'"):
        sched = [{"pattern": "full", "group": "both"}] + [{"pattern": "gx", "group": "diag"}] * 37
        load_dome("fastage", overrides={"schedule": sched})


def test_reference_scene_has_a_sheet_per_lit_led(dome, mi_rgb):
    from diffcap.stage.scene import build_scene

    I = led_intensities(dome, SubframeSpec("gx", "lon"))
    cam = dome.camera("hs00").scaled(1 / 64)
    d = build_scene(dome, cam, I, {"head": {"type": "sphere", "radius": 0.1}}, reference=True)
    leds = [k for k in d if k.startswith("led")]
    pols = [k for k in d if k.startswith("pol")]
    assert len(leds) == len(pols) == int((I > 0).sum()) == 438 - int((dome.unit_dir[:, 0] == -1).sum())
    # each sheet sits between its LED and the head, 1 cm in front of it
    i = int(leds[0][3:])
    M = np.array(d[f"pol{i:04d}"]["to_world"].matrix)
    np.testing.assert_allclose(np.linalg.norm(M[:3, 3] - dome.led_pos[i]), 0.01, atol=1e-9)


def test_reference_sheets_polarize_lat_horizontally_for_the_frontal_camera(dome):
    """Malus through the reference chain: a 'lat' LED near the frontal camera's axis, mirrored by a
    smooth black dielectric sphere, arrives horizontally polarized (S1/S0 = +1), so the vertical
    analyzer blocks it (cross); the 'lon' LED arrives vertical (parallel)."""
    from diffcap.core import mitsuba_env
    from diffcap.stage.scene import build_scene

    mi = mitsuba_env.init("mono_polarized")
    try:
        cam = dome.camera("hs00").scaled(1 / 32)
        u = int(np.argsort(dome.unit_dir[:, 2])[-2])  # second unit from the +z axis (8 deg off-axis)
        out = {}
        for g, name in enumerate(dome.config.lights.groups):
            I = np.where((dome.led_unit == u) & (dome.led_group == g), 50.0, 0.0)
            shapes = {"head": {"type": "sphere", "radius": 0.1, "bsdf": {
                "type": "pplastic", "alpha": 0.05, "diffuse_reflectance": {"type": "rgb", "value": [0.0] * 3}}}}
            S = np.array(mi.render(mi.load_dict(build_scene(dome, cam, I, shapes, reference=True, spp=32),
                                                optimize=False)))
            S0, S1 = S[..., 1], S[..., 4]
            m = S0 > 0.5 * S0.max()
            out[name] = (S1[m].sum() / S0[m].sum(), ((S0 - S1) / 2).sum() / S0.sum())
        assert out["lat"][0] > 0.999 and out["lat"][1] < 1e-4      # cross: analyzer passes < 0.01 %
        assert out["lon"][0] < -0.999 and out["lon"][1] > 0.999    # parallel: analyzer passes all
    finally:
        mitsuba_env.init("rgb")


def test_a_cropped_camera_sees_the_same_rays_and_projections():
    """Pixel (i, j) of a crop at (x0, y0) is pixel (i + y0, j + x0) of the whole image."""
    from diffcap.stage.cameras import Camera, look_at_R

    R = look_at_R(np.array([0.3, 0.1, 1.0]), np.zeros(3))
    cam = Camera.pinhole(np.array([[900.0, 0, 255.5], [0, 900.0, 143.5], [0, 0, 1]]), R, -R @ np.array([0.3, 0.1, 1.0]),
                         512, 288)
    crop = cam.cropped(48, 32, 160, 96)
    assert (crop.width, crop.height, crop.name) == (160, 96, cam.name)
    np.testing.assert_allclose(crop.pixel_rays(), cam.pixel_rays()[32:128, 48:208], atol=1e-12)
    X = np.random.default_rng(0).normal(0, 0.05, (20, 3))
    np.testing.assert_allclose(crop.project(X), cam.project(X) - [48, 32], atol=1e-9)
    for bad in ((-1, 0, 10, 10), (500, 0, 16, 10), (0, 0, 0, 10)):
        with pytest.raises(ValueError, match="not inside"):
            cam.cropped(*bad)


@pytest.mark.parametrize("dist", [0.0, 0.05])
def test_a_crops_float32_positions_are_the_whole_images_minus_its_corner(dist):
    """The merge's float32 projection (texels.project) of a crop, of a crop of a crop, is the whole
    image's minus the corner bit for bit, with a principal point float32 cannot hold and with
    distortion (the cv2 path); scaled() starts a new whole image (origin (0, 0))."""
    from diffcap.recover.photometric.texels import project
    from diffcap.stage.cameras import Camera, look_at_R

    R = look_at_R(np.array([0.3, 0.1, 1.0]), np.zeros(3))
    cam = Camera.pinhole(np.array([[900.1, 0, 255.3], [0, 899.7, 143.7], [0, 0, 1]]), R, -R @ np.array([0.3, 0.1, 1.0]),
                         512, 288)
    cam = replace(cam, dist=np.array([dist, 0.0, 0.0, 0.0, 0.0]))
    X = np.random.default_rng(1).normal(0, 0.05, (500, 3))
    xy, z = project(cam, X)
    crop = cam.cropped(48, 32, 300, 200).cropped(16, 8, 200, 100)
    assert crop.origin == (64, 40)
    xy_c, z_c = project(crop, X)
    ok = (xy >= [64, 40]).all(1)  # at and right of / below the corner: exact
    assert ok.sum() > 400
    np.testing.assert_array_equal(xy_c[ok], xy[ok] - np.float32([64, 40]))
    np.testing.assert_array_equal(z_c, z)
    assert crop.scaled(0.5).origin == (0, 0) and cam.origin == (0, 0)
