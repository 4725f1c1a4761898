"""Ground-truth textures: spectral skin albedo vs measured ranges, regional variation, the
normal-map convention, geometry-map round trip, and strain-driven wrinkles."""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.core.structures import Mesh
from diffcap.performer import geomap, skin
from diffcap.performer.facemodel import FACE_UV_BOX, load_face_model
from diffcap.performer.textures import TextureConfig, height_to_normal, neutral_textures
from diffcap.performer.wrinkles import WrinkleConfig, dynamic_maps, triangle_strain, wrinkle_energy, wrinkle_fields


@pytest.fixture(scope="module")
def ict(ict_model):
    return ict_model


@pytest.fixture(scope="module")
def neutral(ict):
    mesh = ict.neutral_mesh()
    maps, layers = neutral_textures(mesh, mesh.positions[ict.landmarks], TextureConfig(size=256, melanin=0.05), seed=5)
    return mesh, maps, layers


def test_spectral_white_and_lut():
    # a perfect reflector under D65 is sRGB white (colour-science path)
    np.testing.assert_allclose(skin.spectra_to_linear_rgb(np.ones(41)), 1.0, atol=2e-3)
    m = np.array([[0.01, 0.05], [0.2, 0.35]])
    b = np.array([[0.005, 0.02], [0.04, 0.08]])
    np.testing.assert_allclose(skin.albedo_from_maps(m, b), np.clip(skin.albedo_rgb(m, b), 0, 1), atol=3e-3)


def test_albedo_in_measured_skin_range():
    """Measured facial diffuse albedo (linear sRGB) spans roughly R 0.1-0.7, G 0.03-0.5, B 0.01-0.4,
    with R > G > B; fair skin near (0.55, 0.35, 0.25), dark skin R < 0.3."""
    fair = skin.albedo_rgb(0.03, 0.02)
    dark = skin.albedo_rgb(0.35, 0.02)
    assert 0.5 < fair[0] < 0.7 and 0.3 < fair[1] < 0.5 and 0.18 < fair[2] < 0.4
    assert 0.1 < dark[0] < 0.3 and dark[1] < 0.12
    for mel in np.geomspace(0.01, 0.4, 8):
        rgb = skin.albedo_rgb(mel, 0.02)
        assert rgb[0] > rgb[1] > rgb[2]
    # more melanin: darker in every channel; more blood: redder (R/G up)
    seq = skin.albedo_rgb(np.geomspace(0.01, 0.4, 8), 0.02)
    assert (np.diff(seq, axis=0) < 0).all()
    r1, r2 = skin.albedo_rgb(0.05, 0.01), skin.albedo_rgb(0.05, 0.06)
    assert r2[0] / r2[1] > 1.2 * r1[0] / r1[1]


def test_regional_variation(neutral):
    mesh, maps, layers = neutral
    reg, m = layers.regions, layers.mask

    def mean(x, r):
        w = (reg[r] > 0.6) & m
        return x[w].mean(axis=0)

    redness = maps.albedo[..., 0] / np.maximum(maps.albedo[..., 1], 1e-6)
    assert mean(redness, "lips") > 1.1 * mean(redness, "forehead")
    assert mean(redness, "cheeks") > 1.03 * mean(redness, "forehead")
    lum = maps.albedo.mean(-1)
    assert mean(lum, "brows") < 0.85 * mean(lum, "forehead")
    assert mean(maps.specular, "tzone") > 1.2 * mean(maps.specular, "cheeks")
    assert mean(maps.roughness, "tzone") < mean(maps.roughness, "cheeks")
    np.testing.assert_allclose(np.linalg.norm(maps.normal, axis=-1), 1, atol=1e-5)
    assert maps.normal[..., 2].min() > 0.5
    assert 0.08 <= maps.roughness.min() and maps.roughness.max() <= 0.8
    for a in (maps.albedo, maps.specular, maps.roughness, maps.normal):
        assert a.dtype == np.float32 and np.isfinite(a).all()


def test_textures_deterministic(ict, neutral):
    mesh, maps, _ = neutral
    again, _ = neutral_textures(mesh, mesh.positions[ict.landmarks], TextureConfig(size=256, melanin=0.05), seed=5)
    other, _ = neutral_textures(mesh, mesh.positions[ict.landmarks], TextureConfig(size=256, melanin=0.05), seed=6)
    for f in ("albedo", "specular", "roughness", "normal"):
        np.testing.assert_array_equal(getattr(maps, f), getattr(again, f))
    assert not np.array_equal(maps.normal, other.normal)


def test_normal_map_convention():
    """OpenGL Y+: x along +u (columns), y along +v (up the image). A height rising toward +u
    tilts the normal toward -u; rising toward +v (toward row 0) tilts it toward -v."""
    S, tmm, slope = 32, 0.1, 0.2
    jj, ii = np.meshgrid(np.arange(S, dtype=np.float32), np.arange(S, dtype=np.float32))
    n = height_to_normal(slope * jj * tmm, tmm)[S // 2, S // 2]
    np.testing.assert_allclose(n, np.array([-slope, 0, 1]) / np.hypot(slope, 1), atol=1e-5)
    n = height_to_normal(slope * (S - ii) * tmm, tmm)[S // 2, S // 2]  # rises toward row 0 = +v
    np.testing.assert_allclose(n, np.array([0, -slope, 1]) / np.hypot(slope, 1), atol=1e-5)


def test_geometry_map_planar_exact():
    """On a plane (position linear in UV) the map and its inverse are exact."""
    g = np.linspace(0.05, 0.95, 12)
    u, v = np.meshgrid(g, g)
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(np.float32)
    P = np.stack([0.2 * uv[:, 0] - 0.1, 0.3 * uv[:, 1], 0.05 * uv[:, 0] + 0.02 * uv[:, 1]], 1).astype(np.float32)
    q = np.arange(144).reshape(12, 12)
    f = np.concatenate([np.stack([q[:-1, :-1], q[:-1, 1:], q[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([q[:-1, :-1], q[1:, 1:], q[1:, :-1]], -1).reshape(-1, 3)]).astype(np.int32)
    mesh = Mesh(P, f, uv, f.copy(), {"skin": np.arange(len(f), dtype=np.int32)})
    gm, mask = geomap.geometry_map(mesh, 128, return_mask=True)
    back = geomap.sample_vertices(gm, mesh)
    assert np.abs(back - P).max() < 2e-6
    jj, ii = np.meshgrid(np.arange(128), np.arange(128))
    uu, vv = (jj + 0.5) / 128, 1 - (ii + 0.5) / 128   # NOTATION.md texel centres
    np.testing.assert_allclose(gm[mask][:, 0], (0.2 * uu - 0.1)[mask], atol=1e-6)
    np.testing.assert_allclose(gm[mask][:, 1], (0.3 * vv)[mask], atol=1e-6)


def test_geometry_map_roundtrip_face(ict):
    """256^2 geometry map of the ICT face tile -> vertices: mean < 0.4 mm, 95% < 1.6 mm."""
    w = np.zeros(53, np.float32)
    w[ict.expression_index("jawOpen")] = 0.6
    mesh = ict.mesh(ict.sample_identity(2), w)
    err = geomap.round_trip_error(mesh, 256, ("face",), FACE_UV_BOX) * 1000
    assert err.mean() < 0.4 and np.percentile(err, 95) < 1.6


def test_strain_closed_form():
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    P0 = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0]], np.float32)
    m0 = Mesh(P0, np.array([[0, 1, 2]], np.int32), uv, np.array([[0, 1, 2]], np.int32), {"skin": np.array([0], np.int32)})
    m1 = m0.with_positions(P0 * np.array([0.8, 1.1, 1.0], np.float32))  # 20% compression along u, 10% stretch v
    c, d, s = triangle_strain(m0, m1, np.array([0]))
    assert c[0] == pytest.approx(0.2, abs=1e-6) and s[0] == pytest.approx(0.1, abs=1e-6)
    assert abs(d[0, 0]) == pytest.approx(1, abs=1e-6)
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32)  # rigid motion: no strain
    c, _, s = triangle_strain(m0, m0.with_positions(P0 @ R.T + 0.3), np.array([0]))
    assert c[0] < 1e-6 and s[0] < 1e-6


def _weights(ict, names, w):
    x = np.zeros(53, np.float32)
    for n in names:
        x[ict.expression_index(n)] = w
    return x


def test_wrinkles_zero_at_neutral_and_grow(ict, neutral):
    mesh, maps, layers = neutral
    cfg = WrinkleConfig()
    f0 = wrinkle_fields(mesh, ict.mesh(None, np.zeros(53, np.float32)), layers, cfg)
    assert not f0.height.any() and not f0.blood_delta.any()
    d0 = dynamic_maps(maps, layers, f0)
    for k in ("albedo", "specular", "roughness", "normal"):
        np.testing.assert_array_equal(getattr(d0, k), getattr(maps, k))
    reg = layers.regions
    cases = {  # driving shapes -> region that must wrinkle most
        "forehead": ["browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"],
        "nasolabial": ["mouthSmile_L", "mouthSmile_R"],
        "glabella": ["browDown_L", "browDown_R"],
        "crows_feet": ["eyeSquint_L", "eyeSquint_R", "cheekSquint_L", "cheekSquint_R"],
    }
    for region, names in cases.items():
        e = [wrinkle_energy(wrinkle_fields(mesh, ict.mesh(None, _weights(ict, names, w)), layers, cfg), reg[region])
             for w in (0.0, 0.4, 0.7, 1.0)]
        assert e[0] == 0 and e[1] < e[2] < e[3], (region, e)
        others = [wrinkle_energy(wrinkle_fields(mesh, ict.mesh(None, _weights(ict, names, 1.0)), layers, cfg), reg[r])
                  for r in cases if r != region and r != "glabella" and region != "glabella"]
        assert all(e[3] > o for o in others), (region, e[3], others)
    # blood flow: albedo changes where the skin is compressed
    fs = wrinkle_fields(mesh, ict.mesh(None, _weights(ict, cases["nasolabial"], 1.0)), layers, cfg)
    ds = dynamic_maps(maps, layers, fs)
    changed = np.abs(ds.albedo - maps.albedo).max(-1) > 1e-4
    assert changed.any() and (fs.compression[changed] + np.abs(fs.blood_delta[changed])).min() > 0
