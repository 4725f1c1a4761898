"""Texture stabilization (Sec. 4.2, Eqs. 1-5): warp, losses, drift removal, checkpoints, CLI.

Drift test: aligned ground-truth textures G_t = N * W_t (a pore-level neutral albedo times a
wrinkle shading that changes over time) are drifted by known smooth UV fields of ~2 texels
RMS, T_t(x) = G_t(x + d_t(x)); Phi is trained on the T_t alone (unsupervised) and the residual
misalignment |F(x) + d(x + F(x))| is measured in texels. Goal of the issue: >= 3x smaller.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from diffcap.core.errors import InputError
from diffcap.recover.stabilize import model as S

SIZE, FRAMES, DRIFT = 64, 6, 2.0
RATIO_GOAL = 3.0


def _sequence(size=SIZE, frames=FRAMES, drift=DRIFT, seed=0):
    from diffcap.testing.scenes import aligned_albedo_sequence

    N, G = aligned_albedo_sequence(size, frames)
    D = np.stack([S.smooth_drift(size, drift, seed=seed * 100 + t) for t in range(frames)])
    A = np.stack([S.warp_np(g, d) for g, d in zip(G, D)])
    mask = np.zeros((size, size), np.float32)
    mask[4:-4, 4:-4] = 1
    return A, N, D, G, mask


@pytest.fixture(scope="module")
def trained():
    A, N, D, G, mask = _sequence()
    cfg = S.StabilizeConfig(base_channels=8, iterations=100)
    net, hist = S.train(A, N, mask, cfg)
    F, W = S.predict(net, A, N, mask)
    return dict(A=A, N=N, D=D, G=G, mask=mask, net=net, hist=hist, F=F, W=W, cfg=cfg)


def test_warp_constant_shift_is_exact():
    x = torch.arange(4 * 6, dtype=torch.float64).reshape(1, 1, 4, 6)
    flow = torch.zeros(1, 2, 4, 6, dtype=torch.float64)
    flow[:, 0] = 1.0  # T(x + 1 column)
    out = S.warp(x, flow)
    assert torch.allclose(out[..., :-1], x[..., 1:])
    # numpy and torch warps agree at a fractional shift
    rng = np.random.default_rng(0)
    img = rng.random((16, 16, 3)).astype(np.float32)
    f = np.full((16, 16, 2), 0.37, np.float32)
    a = S.warp_np(img, f)
    b = S.warp(torch.from_numpy(img.transpose(2, 0, 1))[None], torch.from_numpy(f.transpose(2, 0, 1))[None])
    assert np.abs(a - b[0].numpy().transpose(1, 2, 0))[1:-1, 1:-1].max() < 1e-5


def test_warp_gradient_matches_finite_differences():
    torch.manual_seed(0)
    x = torch.rand(1, 2, 8, 8, dtype=torch.float64)
    flow = (0.3 * torch.randn(1, 2, 8, 8, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: S.warp(x, f), (flow,), eps=1e-6, atol=1e-5)


def test_residual_of_exact_inverse_is_small():
    d = S.smooth_drift(64, 2.0, seed=3)
    inv = -S.warp_np(d, -d)  # fixed-point approximation of the inverse field
    inv = -S.warp_np(d, inv)
    r = S.residual_misalignment(inv, d)
    assert r["before_mean"] == pytest.approx(2.0, rel=0.25)
    assert r["after_mean"] < 0.02 * r["before_mean"]


def test_stabilization_removes_injected_drift(trained):
    ratios = [S.residual_misalignment(trained["F"][t], trained["D"][t], trained["mask"]) for t in range(FRAMES)]
    before = np.mean([r["before_mean"] for r in ratios])
    after = np.mean([r["after_mean"] for r in ratios])
    assert before == pytest.approx(DRIFT, rel=0.35)
    assert before / after >= RATIO_GOAL, (before, after)
    # the training loss falls, and the stabilized albedo is closer to the aligned truth
    h = trained["hist"]
    assert h[-1]["fid"] < 0.97 * h[0]["fid"]
    m = trained["mask"] > 0
    for t in range(FRAMES):
        a, _, _ = S.apply(trained["F"][t], trained["A"][t])
        assert np.abs(a - trained["G"][t])[m].mean() < np.abs(trained["A"][t] - trained["G"][t])[m].mean()


def test_wrinkle_map_is_temporally_smooth(trained):
    W = trained["W"]
    assert W.shape == (FRAMES, SIZE, SIZE, 3) and (W > 0).all()
    assert np.abs(np.diff(W, axis=0)).mean() < 0.05


def test_same_warp_on_specular_and_normal(trained):
    F = trained["F"][1]
    alb = trained["A"][1]
    spec = alb[..., 1].copy()
    n = np.zeros_like(alb)
    n[..., 2] = 1.0
    n[..., 0] = 0.2 * alb[..., 0]
    a, s, nn = S.apply(F, alb, spec, n)
    assert np.allclose(s, a[..., 1], atol=1e-6)
    assert np.allclose(np.linalg.norm(nn, axis=-1), 1.0, atol=1e-5)
    # a 2x larger map gets the same warp in its own texels
    big = cv2.resize(alb, (2 * SIZE, 2 * SIZE), interpolation=cv2.INTER_LINEAR)
    a2, _, _ = S.apply(F, big)
    assert np.abs(cv2.resize(a2, (SIZE, SIZE), interpolation=cv2.INTER_AREA) - a)[8:-8, 8:-8].mean() < 0.02


def test_checkpoint_round_trip_and_mismatch(trained, tmp_path):
    p = tmp_path / "phi.pt"
    S.save_checkpoint(p, trained["net"])
    net = S.load_checkpoint(p, trained["cfg"])
    F, _ = S.predict(net, trained["A"][:2], trained["N"], trained["mask"])
    assert np.allclose(F, trained["F"][:2], atol=1e-6)
    with pytest.raises(InputError, match="base_channels"):
        S.load_checkpoint(p, S.StabilizeConfig(base_channels=16))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="unreadable"):
        S.load_checkpoint(tmp_path / "bad.pt")


def test_bad_inputs_raise():
    A, N, _, _, mask = _sequence(frames=2)
    with pytest.raises(InputError, match="at least 2"):
        S.check_inputs(A[:1], N, mask, S.StabilizeConfig())
    with pytest.raises(InputError, match="divisible"):
        S.check_inputs(A[:, :60, :60], N[:60, :60], mask[:60, :60], S.StabilizeConfig())
    bad = A.copy()
    bad[0, 3, 3, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        S.check_inputs(bad, N, mask, S.StabilizeConfig())


def test_stabilize_cli(tmp_path):
    from diffcap.cli import main
    from diffcap.core import exr

    A, N, D, G, mask = _sequence(frames=4, seed=1)
    from diffcap.recover import mapfiles

    rec = tmp_path / "recovered"
    n = np.zeros(A.shape[1:], np.float32)
    n[..., 2] = 1
    for f in range(4):
        src = N if f == 0 else A[f]  # frame 0 is the neutral
        mapfiles.write_maps(rec, f, {"albedo": src, "specular": src[..., 1], "normal_tangent": n, "weight": mask})
    out = tmp_path / "stab"
    rc = main(["recover", "stabilize", str(rec), "--out", str(out), "--preset", "stabilize_tiny",
               "--set", "net.iterations=40"])
    assert rc == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete"
    for name in ("phi.pt", "previews/before_after.png", "frames/f0003/maps.exr", "frames/f0003/warp.exr", "losses.json"):
        assert name in man["outputs"], name
    m = json.loads((out / "metrics.json").read_text())
    assert np.mean(m["l1_to_neutral_after"][1:]) < np.mean(m["l1_to_neutral_before"][1:])
    # reuse the checkpoint; a missing folder is a one-line error
    rc = main(["recover", "stabilize", str(rec), "--out", str(tmp_path / "stab2"), "--preset", "stabilize_tiny",
               "--checkpoint", str(out / "phi.pt")])
    assert rc == 0
    assert main(["recover", "stabilize", str(tmp_path / "none"), "--out", str(tmp_path / "x")]) == 2


@pytest.mark.parametrize("preset", ["stabilize_default", "stabilize_tiny", "geometry_default", "geometry_tiny"])
def test_presets_load(preset):
    from diffcap.recover.cli_geometry import load_run_preset
    from diffcap.recover.geometry.run import GeometryRunConfig
    from diffcap.recover.stabilize.run import StabilizeRunConfig

    cls = StabilizeRunConfig if preset.startswith("stabilize") else GeometryRunConfig
    cfg = load_run_preset(cls, preset)
    if cls is StabilizeRunConfig:
        assert cfg.net.init_flow == "dis" and cfg.train_size % 16 == 0
    else:
        assert cfg.geometry.fit.l1_start > cfg.geometry.fit.l1_expression
        assert len(cfg.geometry.views) in (0, 8)
