"""The asset renderer (diffcap.asset.renderer) and its differentiable twin (render_bridge.PBRRenderer).

- Same physics, different code path: the ground-truth toy performer relit by the asset renderer
  under the dome's full-on pattern (both polarization groups) agrees with the capture's fast
  renderer (its own analytic LED loop) on the same frame and view, camera without analyzer.
  Tolerance: the RGB variant reflects the polarized LED light as if unpolarized (mean of the s
  and p Fresnel reflectances); with both groups lit the two orthogonal polarizations average out,
  so the masked mean must agree to 1 %, and per pixel the squared difference to the capture must
  be what Monte Carlo noise explains (estimated from two independent seeds), within 25 %.
- The bridge's forward pass matches the evaluation render of the same content (its gradients
  against finite differences: tests/test_asset_render_bridge.py).
- Geometry-map sampling equals the training loss's ``grid_sample``; environment maps round-trip.
"""
import numpy as np
import pytest
import torch

from diffcap.core.errors import InputError


@pytest.fixture(scope="module")
def toy(mi_rgb):
    from diffcap.dataset.toy import ToyPerformer

    run = ToyPerformer(n_frames=3, seed=3)
    return run, run.mesh(1), run.maps(1)


def test_relit_truth_matches_the_capture_render_under_full_on(toy, dome):
    from diffcap.asset import renderer as R
    from diffcap.capture.content import mesh_content
    from diffcap.capture.fast import FastRenderer
    from diffcap.capture.materials import part_materials
    from diffcap.stage.config import SubframeSpec

    run, mesh, maps = toy
    content = mesh_content(mesh, part_materials(maps, ("skin",))["skin"])
    cam = dome.cameras_of("machine_vision")[0].scaled(1 / 32)
    assert cam.polarizer_deg is None
    out = FastRenderer(dome, cam, content, spp=16).render([SubframeSpec("full", "both")], gt=True)
    key = ("full", "both")
    cap = out["diffuse"][key] + out["specular"][key]
    a = R.render(content, cam, R.LightSpec("dome"), dome=dome, spp=256, seed=1)
    b = R.render(content, cam, R.LightSpec("dome"), dome=dome, spp=256, seed=2)
    m = (out["gt"]["alpha"] > 0.999) & (a.alpha > 0.999) & (b.alpha > 0.999)
    assert m.sum() > 400
    ratio = a.rgb[m].mean() / cap[m].mean()
    assert abs(ratio - 1) < 0.01, ratio
    noise_var = ((a.rgb[m] - b.rgb[m]) ** 2).mean() / 2
    mse = ((a.rgb[m] - cap[m]) ** 2).mean()
    assert mse < 1.25 * noise_var, (mse, noise_var)


def test_lights_and_views(toy, dome, tmp_path):
    from diffcap.asset import renderer as R
    from diffcap.capture.content import mesh_content
    from diffcap.capture.materials import part_materials

    _, mesh, maps = toy
    content = mesh_content(mesh, part_materials(maps, ("skin",))["skin"])
    envs = R.write_procedural_envmaps(tmp_path, height=16)
    assert set(envs) == set(R.ENVMAP_NAMES)
    env = R.load_envmap(envs["studio"])
    assert env.shape == (16, 32, 3)
    np.testing.assert_allclose(env, R.procedural_envmap("studio", 16), rtol=0, atol=0)
    cam = R.orbit_camera((0, 0, 0.05), 0.6, 20, 5, 30, 24)
    lights = [R.LightSpec("envmap", path=str(envs["sky"])), R.LightSpec("point"), R.LightSpec("area"),
              R.LightSpec("olat", led=int(np.argmax(dome.led_pos[:, 2])))]
    means = []
    for L in lights:
        r = R.render(content, cam, L, dome=dome, spp=16)
        assert r.rgb.shape == (24, 24, 3) and r.alpha.shape == (24, 24)
        assert 0.2 < r.alpha.mean() < 0.95  # the face covers part of the novel view
        means.append(float(r.rgb[r.alpha > 0.99].mean()))
    assert all(m > 0 for m in means), means
    # a point light's image is linear in its intensity (same samples)
    r1 = R.render(content, cam, R.LightSpec("point"), spp=8, seed=4)
    r2 = R.render(content, cam, R.LightSpec("point", scale=2.0), spp=8, seed=4)
    np.testing.assert_allclose(r2.rgb, 2 * r1.rgb, rtol=1e-5, atol=1e-7)


def test_bad_envmap_and_light_are_input_errors(tmp_path):
    from diffcap.asset import renderer as R
    from diffcap.core import exr

    with pytest.raises(InputError, match="not found"):
        R.load_envmap(tmp_path / "none.exr")
    exr.write_exr(tmp_path / "neg.exr", {"": -np.ones((4, 8, 3), np.float32)})
    with pytest.raises(InputError, match="negative"):
        R.load_envmap(tmp_path / "neg.exr")
    with pytest.raises(InputError, match="needs the dome"):
        R.light_entries(R.LightSpec("dome"))


def test_geometry_map_sampling_matches_grid_sample():
    from diffcap.asset.render_loss import sample_vertices, uv_to_grid
    from diffcap.asset.renderer import vertices_from_geometry_map

    rng = np.random.default_rng(0)
    G = rng.normal(size=(9, 9, 3)).astype(np.float32)
    box = (0.1, 0.2, 0.9, 0.8)
    uv = rng.uniform([0.05, 0.15], [0.95, 0.85], size=(50, 2)).astype(np.float32)
    ref = sample_vertices(torch.from_numpy(G).permute(2, 0, 1), uv_to_grid(uv, box)).numpy()
    np.testing.assert_allclose(vertices_from_geometry_map(G, uv, box), ref, atol=1e-5)


@pytest.fixture(scope="module")
def bridge(toy):
    from diffcap.asset import renderer as R
    from diffcap.asset.render_bridge import PBRRenderer

    run, mesh, maps = toy
    P, F, UV, _, _ = mesh.render_arrays()
    cam = R.orbit_camera((0, 0, 0.05), 0.6, 10, 0, 30, 24)
    small = type(maps)(*(np.ascontiguousarray(x[::16, ::16]) for x in (maps.albedo, maps.specular, maps.roughness,
                                                                          maps.normal)))
    r = PBRRenderer(F, UV, P, small, cam, R.LightSpec("point", intensity=(0.3, 0.3, 0.3)), spp=16, vertex_grad=False)
    return r, P, F, UV, small, cam


def test_bridge_forward_matches_the_evaluation_render(bridge):
    from diffcap.asset import renderer as R
    from diffcap.capture.content import SceneContent, ShapeSpec
    from diffcap.capture.materials import part_materials
    from diffcap.core.structures import vertex_normals

    r, P, F, UV, m, cam = bridge
    with torch.no_grad():
        img = r.render(torch.from_numpy(P), *(torch.from_numpy(np.ascontiguousarray(getattr(m, k)))
                                              for k in ("albedo", "specular", "roughness", "normal")), seed=3).numpy()
    content = SceneContent((ShapeSpec("skin", part_materials(m, ("skin",))["skin"], P, F, UV, vertex_normals(P, F)),))
    ev = R.render(content, cam, R.LightSpec("point", intensity=(0.3, 0.3, 0.3)), spp=256, seed=9)
    msk = ev.alpha > 0.999
    assert abs(img[msk].mean() / ev.rgb[msk].mean() - 1) < 0.02


def test_scene_renderer_update_equals_a_fresh_scene(toy, dome):
    """Updating positions, textures and the camera in place renders what a new scene renders."""
    from diffcap.asset import renderer as R
    from diffcap.capture.content import mesh_content
    from diffcap.capture.materials import part_materials

    run, _, _ = toy
    c0 = mesh_content(run.mesh(0), part_materials(run.maps(0), ("skin",))["skin"])
    c2 = mesh_content(run.mesh(2), part_materials(run.maps(2), ("skin",))["skin"])
    cam0 = R.orbit_camera((0, 0, 0.05), 0.6, 0, 0, 30, 20)
    cam1 = R.orbit_camera((0, 0, 0.05), 0.6, 25, 5, 30, 20)
    light = R.LightSpec("point")
    sr = R.SceneRenderer(c0, cam0, light, spp=8)
    sr.set_content(c2)
    sr.set_camera(cam1)
    a = sr.render(seed=3)
    b = R.render(c2, cam1, light, spp=8, seed=3)
    np.testing.assert_allclose(a.rgb, b.rgb, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.alpha, b.alpha, atol=1e-6)
