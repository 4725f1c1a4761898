"""The torch <-> Dr.Jit render bridge: texture and vertex gradients against finite differences."""
import numpy as np
import pytest
import torch

from diffcap.core import mitsuba_env


@pytest.fixture(scope="module")
def scene():
    mitsuba_env.init("rgb")
    from diffcap.dataset import crops
    from diffcap.dataset.toy import ToyPerformer

    run = ToyPerformer(n_frames=1, grid=13, texture_size=16)
    mesh = run.mesh(0)
    cam = crops.aligned_crop_camera(np.array([0.15, 0.05, 0.6]), mesh.positions[run.landmark_ids()], 0.3, 32)
    return mesh, run.maps(0).albedo, cam


def _weights(shape):
    h, w, _ = shape
    ramp = np.linspace(0.2, 1.0, w, dtype=np.float32)[None, :, None] * np.ones((h, 1, 3), np.float32)
    return torch.from_numpy(ramp)


def test_texture_gradient_matches_finite_differences(scene):
    from diffcap.asset.render_bridge import MeshRenderer

    mesh, albedo, cam = scene
    r = MeshRenderer(mesh.faces, mesh.uv, mesh.positions, albedo, cam, spp=16, vertex_grad=False)
    V = torch.from_numpy(mesh.positions)
    A = torch.from_numpy(albedo.copy()).requires_grad_(True)
    img = r.render(V, A, seed=5)
    W = _weights(img.shape)
    (img * W).mean().backward()
    delta = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, albedo.shape).astype(np.float32))
    grad_dir = float((A.grad * delta).sum())
    h = 0.05
    with torch.no_grad():
        lp = float((r.render(V, A + h * delta, seed=5) * W).mean())
        lm = float((r.render(V, A - h * delta, seed=5) * W).mean())
    fd = (lp - lm) / (2 * h)
    # the image is linear in the albedo and the samples are shared: FD is exact up to float noise
    assert abs(grad_dir - fd) <= 0.02 * abs(fd), (grad_dir, fd)


def test_vertex_gradient_matches_finite_differences(scene):
    from diffcap.asset.render_bridge import MeshRenderer

    mesh, albedo, cam = scene
    r = MeshRenderer(mesh.faces, mesh.uv, mesh.positions, albedo, cam, spp=64, vertex_grad=True)
    A = torch.from_numpy(albedo)
    W = _weights((32, 32, 3))
    direction = torch.tensor([1.0, 0.3, 0.0])
    grads = []
    for seed in (11, 23):
        tx = torch.zeros(1, requires_grad=True)
        V = torch.from_numpy(mesh.positions) + tx * direction
        (r.render(V, A, seed=seed) * W).mean().backward()
        grads.append(float(tx.grad))
    g = float(np.mean(grads))
    h = 0.004  # metres, about one pixel at this zoom
    rf = MeshRenderer(mesh.faces, mesh.uv, mesh.positions, albedo, cam, spp=2048, vertex_grad=False)
    with torch.no_grad():
        V0 = torch.from_numpy(mesh.positions)
        lp = float((rf.render(V0 + h * direction, A, seed=3) * W).mean())
        lm = float((rf.render(V0 - h * direction, A, seed=3) * W).mean())
    fd = (lp - lm) / (2 * h)
    assert abs(fd) > 1e-3  # the move changes the image (silhouette + shading)
    assert abs(g / fd - 1.0) < 0.15, (g, fd)
