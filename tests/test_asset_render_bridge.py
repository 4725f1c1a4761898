"""The torch <-> Dr.Jit render bridge (render_bridge.PBRRenderer): the gradient of every input of
the render loss against finite differences: albedo, specular, roughness, normal map, geometry.

Loss: ``mean(image * W)`` with a horizontal ramp W, linear in the image, so a central finite
difference with the primal samples fixed (same seed) is the derivative up to float noise, and
the adjoint pass's own samples (``seed_grad``) are its only Monte Carlo error. Directions are
one-signed, so the derivative stands well above that noise. Lights: the two point lights a
ground-truth training set stores (lit together, the multi-light path of the asset renderer).
"""
import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def scene(mi_rgb):
    from diffcap.dataset import crops
    from diffcap.dataset.toy import ToyPerformer
    from diffcap.stage.lighting import LightSpec

    run = ToyPerformer(n_frames=1, grid=13, texture_size=16)
    mesh, maps = run.mesh(0), run.maps(0)
    cam = crops.aligned_crop_camera(np.array([0.15, 0.05, 0.6]), mesh.positions[run.landmark_ids()], 0.3, 24)
    lights = [LightSpec("point", position=L.position, intensity=L.intensity) for L in crops.DEFAULT_LIGHTS]
    return mesh, maps, cam, lights


def _inputs(mesh, maps):
    ins = {k: torch.from_numpy(np.ascontiguousarray(getattr(maps, k), np.float32))
           for k in ("albedo", "specular", "roughness", "normal")}
    return torch.from_numpy(mesh.positions), ins


W = torch.linspace(0.2, 1.0, 24)[None, :, None].expand(24, 24, 3)


# spp: the normal map's adjoint is the noisiest (at 32 spp three adjoint seeds gave -0.0044 to
# -0.0055 against a derivative of -0.0045; at 256 spp -0.0047 to -0.0049 against -0.0047)
@pytest.mark.parametrize("name, h, tol, spp", [("albedo", 0.05, 0.03, 32), ("specular", 0.05, 0.03, 32),
                                               ("roughness", 0.02, 0.05, 32), ("normal", 0.05, 0.05, 256)])
def test_texture_gradients_match_finite_differences(scene, name, h, tol, spp):
    from diffcap.asset.render_bridge import PBRRenderer

    mesh, maps, cam, lights = scene
    r = PBRRenderer(mesh.faces, mesh.uv, mesh.positions, maps, cam, lights, spp=spp, vertex_grad=False)
    V, ins = _inputs(mesh, maps)
    x = {k: v.clone().requires_grad_(k == name) for k, v in ins.items()}
    (r.render(V, **x, seed=5) * W).mean().backward()
    rng = np.random.default_rng(1)
    delta = rng.uniform(0.5, 1.0, ins[name].shape).astype(np.float32)
    if name == "normal":  # tilt every normal towards +x (one-signed in the tangent plane)
        delta[..., 1:] = 0.0
    delta = torch.from_numpy(delta)
    g = float((x[name].grad * delta).sum())
    with torch.no_grad():
        lp = float((r.render(V, **{**ins, name: ins[name] + h * delta}, seed=5) * W).mean())
        lm = float((r.render(V, **{**ins, name: ins[name] - h * delta}, seed=5) * W).mean())
    fd = (lp - lm) / (2 * h)
    assert abs(fd) > 1e-5, (name, fd)
    assert abs(g - fd) <= tol * abs(fd), (name, g, fd)


def test_geometry_gradient_matches_finite_differences(scene):
    """Vertex gradient (projective integrator, silhouettes included) of a rigid translation,
    mean of two adjoint seeds, against central differences of a 2048-spp render."""
    from diffcap.asset.render_bridge import PBRRenderer

    mesh, maps, cam, lights = scene
    r = PBRRenderer(mesh.faces, mesh.uv, mesh.positions, maps, cam, lights, spp=64, vertex_grad=True)
    V0, ins = _inputs(mesh, maps)
    direction = torch.tensor([1.0, 0.3, 0.0])
    grads = []
    for seed in (11, 23):
        tx = torch.zeros(1, requires_grad=True)
        (r.render(V0 + tx * direction, **ins, seed=seed) * W).mean().backward()
        grads.append(float(tx.grad))
    g = float(np.mean(grads))
    h = 0.004  # metres, about one pixel at this zoom
    rf = PBRRenderer(mesh.faces, mesh.uv, mesh.positions, maps, cam, lights, spp=2048, vertex_grad=False)
    with torch.no_grad():
        lp = float((rf.render(V0 + h * direction, **ins, seed=3) * W).mean())
        lm = float((rf.render(V0 - h * direction, **ins, seed=3) * W).mean())
    fd = (lp - lm) / (2 * h)
    assert abs(fd) > 1e-3, fd  # the move changes the image (silhouette + shading)
    assert abs(g / fd - 1.0) < 0.15, (g, fd)
