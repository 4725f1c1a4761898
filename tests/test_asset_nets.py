"""Network shapes (tiny and paper sizes), rigid pose decoding, mapping, texture composition."""
import numpy as np
import pytest
import torch

from diffcap.asset.geometry import GeometryVAE, random_rigid, rotation_from_6d
from diffcap.asset.model import FacialAsset, ModelConfig
from diffcap.asset.nets import NetConfig
from diffcap.asset.texture import compose_full
from diffcap.asset.train import load_config


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _check_shapes(cfg: ModelConfig, B=1):
    m = FacialAsset(cfg).eval()
    with torch.no_grad():
        img = torch.rand(B, 3, cfg.image_size, cfg.image_size)
        e = m.expr.encode(img)
        assert e["exp"][0].shape == (B, cfg.z_exp) and e["exp"][1].shape == (B, cfg.z_exp)
        assert e["view"][0].shape == (B, cfg.z_view)
        assert m.expr.decode(e["exp"][0], e["view"][0]).shape == img.shape
        g = torch.rand(B, 3, cfg.geometry_size, cfg.geometry_size)
        eg = m.geom.encode(g)
        assert eg["geo"][0].shape == (B, cfg.z_geo) and eg["pose"][0].shape == (B, cfg.z_pose)
        assert m.geom.decode(eg["geo"][0], eg["pose"][0]).shape == g.shape
        t = torch.rand(B, 7, cfg.texture_size, cfg.texture_size)
        zt = m.tex.encode(t)["tex"][0]
        assert zt.shape == (B, cfg.z_tex)
        assert m.tex.decode(zt).shape == t.shape
        zg, zt2 = m.map(e["exp"][0])
        assert zg.shape == (B, cfg.z_geo) and zt2.shape == (B, cfg.z_tex)
        G, W, T = m.infer(img)
        assert G.shape == g.shape and W.shape == t.shape and T.shape == t.shape
    return m


def test_shapes_tiny_preset():
    _check_shapes(load_config("tiny").model, B=2)


def test_shapes_paper_preset():
    cfg = load_config("paper").model
    assert (cfg.image_size, cfg.geometry_size, cfg.texture_size) == (256, 256, 512)
    assert cfg.z_exp == cfg.z_view == cfg.z_pose == 256
    assert len(cfg.expression.enc_channels) == 6 and len(cfg.expression.dec_channels) == 5
    m = _check_shapes(cfg)
    convs = [l for l in m.expr.enc.net if isinstance(l, torch.nn.Conv2d)]
    assert [(c.kernel_size, c.stride) for c in convs] == [((5, 5), (2, 2))] * 6
    # the indicator channel: every decoder convolution takes one extra input channel
    dec_convs = [l for l in m.expr.dec.modules() if isinstance(l, torch.nn.Conv2d)]
    assert all(c.in_channels % 2 == 1 for c in dec_convs)


def test_indicator_channel_changes_output():
    torch.manual_seed(0)
    cfg = load_config("tiny").model
    m = FacialAsset(cfg).eval()
    z = torch.randn(2, cfg.z_exp), torch.randn(2, cfg.z_view)
    with torch.no_grad():
        a = m.expr.decode(*z)
        b = m.expr.decode(*z, indicator=torch.zeros(2))
        c = m.expr.decode(*z, indicator=torch.ones(2))
    assert torch.equal(a, b)  # default indicator is 0 (the performer)
    assert (a - c).abs().max() > 1e-4


def test_expression_encoder_sees_the_standardised_crop():
    """E_e encodes (img - in_mean) / in_scale; a state dict without the statistics (written
    before they existed) loads as the identity (zero mean, unit scale) and encodes the raw crop."""
    torch.manual_seed(0)
    cfg = load_config("tiny").model
    m = FacialAsset(cfg).eval()
    img = torch.rand(2, 3, cfg.image_size, cfg.image_size)
    mean = torch.rand(1, 3, cfg.image_size, cfg.image_size)
    with torch.no_grad():
        raw = m.expr.head(m.expr.enc((img - mean) / 0.25))["exp"][0]
        m.expr.set_input_statistics(mean, 0.25)
        assert torch.allclose(m.expr.encode(img)["exp"][0], raw, atol=1e-6)
        old = {k: v for k, v in m.state_dict().items() if not k.startswith("expr.in_")}
        m2 = FacialAsset(cfg).eval()
        m2.load_state_dict(old)
        assert torch.equal(m2.expr.in_mean, torch.zeros_like(mean)) and float(m2.expr.in_scale) == 1.0
        assert torch.allclose(m2.expr.encode(img)["exp"][0], m2.expr.head(m2.expr.enc(img))["exp"][0])


def test_expression_encoder_dropout_only_where_asked_and_in_train_mode():
    """encode(dropout=p): rate 0 is the plain encoding; p > 0 in train mode drops features (another
    latent, a different one per draw); in eval mode nothing is dropped."""
    torch.manual_seed(0)
    cfg = load_config("tiny").model
    m = FacialAsset(cfg).train()
    img = torch.rand(2, 3, cfg.image_size, cfg.image_size)
    with torch.no_grad():
        plain = m.expr.encode(img)["exp"][0]
        assert torch.equal(m.expr.encode(img, dropout=0.0)["exp"][0], plain)
        a, b = (m.expr.encode(img, dropout=0.5)["exp"][0] for _ in range(2))
        assert not torch.allclose(a, plain) and not torch.allclose(a, b)
        m.eval()
        assert torch.equal(m.expr.encode(img, dropout=0.5)["exp"][0], plain)


def test_rotation_6d_is_orthonormal():
    R = rotation_from_6d(torch.randn(64, 6, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    assert torch.allclose(R.transpose(1, 2) @ R, eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(64, dtype=torch.float64), atol=1e-12)


def _procrustes_residual(A: np.ndarray, B: np.ndarray) -> float:
    """RMS residual of the best rigid fit B ~ R A + t (Kabsch), points (N, 3)."""
    a0, b0 = A - A.mean(0), B - B.mean(0)
    U, _, Vt = np.linalg.svd(a0.T @ b0)
    d = np.sign(np.linalg.det(U @ Vt))
    R = (U @ np.diag([1, 1, d]) @ Vt).T
    return float(np.sqrt(((a0 @ R.T - b0) ** 2).sum(1).mean()))


def test_pose_latent_moves_face_only_rigidly():
    torch.manual_seed(1)
    vae = GeometryVAE(32, 16, 8, NetConfig([16, 32, 64], [32, 16, 16]), pose_hidden=32)
    for p in vae.pose.parameters():  # make M_p far from its identity initialisation
        torch.nn.init.normal_(p, std=0.5)
    torch.nn.init.normal_(vae.dec.out.weight, std=0.1)  # and D_g' away from its zero (template) start
    vae.template.normal_()
    zg = torch.randn(1, 16)
    with torch.no_grad():
        outs = [vae.decode(zg, torch.randn(1, 8) * 3)[0].reshape(3, -1).T.double().numpy() for _ in range(4)]
    spread = max(np.abs(o - outs[0]).max() for o in outs[1:])
    assert spread > 0.1  # the pose latent does move the face
    for o in outs[1:]:
        assert _procrustes_residual(outs[0], o) < 1e-5 * max(1.0, np.abs(o).max())
    # and the geometry latent changes shape (not just pose)
    with torch.no_grad():
        other = vae.decode(torch.randn(1, 16), torch.zeros(1, 8))[0].reshape(3, -1).T.double().numpy()
        base = vae.decode(zg, torch.zeros(1, 8))[0].reshape(3, -1).T.double().numpy()
    assert _procrustes_residual(base, other) > 1e-3


def test_random_rigid_bounds():
    g = torch.Generator().manual_seed(0)
    R, t = random_rigid(256, 10.0, 0.1, g)
    ang = torch.rad2deg(torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)))
    assert float(ang.max()) <= 10.0 + 1e-4 and float(ang.max()) > 8.0
    assert float(t.abs().max()) <= 0.1
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3).expand(256, 3, 3), atol=1e-5)


def test_compose_full_upsamples_wrinkles_onto_neutral():
    neutral = torch.zeros(7, 64, 64)
    neutral[5] = 1.0  # flat normal (0, 0, 1)
    W = torch.zeros(1, 7, 16, 16)
    W[0, 0] = 0.25  # constant albedo-R offset
    W[0, 3] = 0.1   # tilt the normal in x
    out = compose_full(W, neutral)
    assert out.shape == (1, 7, 64, 64)
    assert torch.allclose(out[0, 0], torch.full((64, 64), 0.25))
    n = out[0, 3:6]
    assert torch.allclose(n.norm(dim=0), torch.ones(64, 64), atol=1e-6)
    assert torch.allclose(n[0], torch.full((64, 64), 0.1 / np.sqrt(1.01)), atol=1e-6)


def test_texture_error_weighs_large_residuals_with_its_squared_part():
    """texture_error: with sq = 0 it is the plain L1 in units of the scale (the tiny preset's loss,
    unchanged); with sq it adds sq x the mean squared standardised residual. On a sparse residual
    (one large texel among many tiny ones, as wrinkles are) L1's gradient has the same size at every
    texel, while the squared part's is proportional to the error: it is what lets the large texel
    dominate."""
    from diffcap.asset import losses as L

    g = torch.Generator().manual_seed(0)
    T = torch.rand(2, 7, 8, 8, generator=g)
    res = torch.full_like(T, 1e-3) * torch.sign(torch.randn(T.shape, generator=g))
    res[0, 0, 3, 3] = 0.5
    rec = (T + res).requires_grad_(True)
    scale = torch.tensor(0.02)
    assert torch.equal(L.texture_error(rec, T, scale), L.l1(rec, T) / scale)
    e = res / scale
    assert float(L.texture_error(rec, T, scale, 2.0)) == pytest.approx(float(e.abs().mean() + 2.0 * e.pow(2).mean()), rel=1e-6)
    (gl1,) = torch.autograd.grad(L.texture_error(rec, T, scale), rec)
    assert float(gl1.abs().max()) == pytest.approx(float(gl1.abs().min()), rel=1e-6)  # sign only
    (gsq,) = torch.autograd.grad(L.texture_error(rec, T, scale, 1.0) - L.texture_error(rec, T, scale), rec)
    ratio = float(gsq[0, 0, 3, 3].abs() / gsq[1, 1, 1, 1].abs())
    assert ratio == pytest.approx(500.0, rel=1e-4)


def test_a_checkpoint_without_a_later_model_field_resumes():
    """Checkpoint model args that lack a field which declares what its absence means
    (``wrinkle_maps``: the code had wrinkle maps before the switch existed) match a preset that
    means the same and are refused, with the field named, when the preset changes it; a missing
    field without that declaration is refused."""
    from dataclasses import replace

    from diffcap.asset.model import model_args
    from diffcap.asset.train import check_model_args
    from diffcap.core.errors import ConfigError

    cfg = load_config("tiny").model
    old = model_args(cfg)
    assert cfg.wrinkle_maps
    del old["wrinkle_maps"]
    check_model_args(old, model_args(cfg), "old.pt")
    with pytest.raises(ConfigError, match="wrinkle_maps"):
        check_model_args(old, model_args(replace(cfg, wrinkle_maps=False)), "old.pt")
    older = model_args(cfg)
    del older["z_exp"]
    with pytest.raises(ConfigError, match="z_exp"):
        check_model_args(older, model_args(cfg), "old.pt")
