"""Image and map metrics against values computed by hand on synthetic pairs."""
import math

import numpy as np
import pytest

from diffcap.core.errors import InputError
from diffcap.evaluation import metrics as M


def test_psnr_of_a_constant_offset():
    ref = np.full((16, 16, 3), 0.5, np.float32)
    est = np.full((16, 16, 3), 0.6, np.float32)
    # MSE at 8-bit range = (0.1 * 255)^2 -> PSNR = 20 log10(255 / 25.5) = 20 dB
    assert M.psnr(est, ref) == pytest.approx(20.0, abs=1e-4)
    # only the masked pixels count: an error outside the mask changes nothing
    mask = np.zeros((16, 16), np.float32)
    mask[4:12, 4:12] = 1
    est2 = est.copy()
    est2[0, 0] = 1.0
    assert M.psnr(est2, ref, mask) == pytest.approx(20.0, abs=1e-4)
    est3 = est.copy()
    est3[8, 8] = 0.5  # one exact pixel of 64: MSE * 63/64
    assert M.psnr(est3, ref, mask) == pytest.approx(20.0 - 10 * math.log10(63 / 64), abs=1e-4)


def test_ssim_of_constant_images():
    a, b = 0.5, 0.6
    ref = np.full((32, 32, 3), a, np.float32)
    est = np.full((32, 32, 3), b, np.float32)
    A, B, C1 = 255 * a, 255 * b, (0.01 * 255) ** 2
    expected = (2 * A * B + C1) / (A * A + B * B + C1)  # luminance term; variances are 0
    assert M.ssim(est, ref) == pytest.approx(expected, abs=1e-6)
    rng = np.random.default_rng(0)
    x = rng.random((32, 32, 3)).astype(np.float32)
    assert M.ssim(x, x) == pytest.approx(1.0, abs=1e-9)


def test_flip_is_zero_for_identical_and_grows_with_the_error():
    rng = np.random.default_rng(1)
    ref = rng.random((24, 24, 3)).astype(np.float32)
    assert M.flip(ref, ref, hdr=False) == pytest.approx(0.0, abs=1e-7)
    e1 = M.flip(np.clip(ref * 0.95, 0, 1), ref, hdr=False)
    e2 = M.flip(np.clip(ref * 0.6, 0, 1), ref, hdr=False)
    assert 0 < e1 < e2
    h1 = M.flip(ref * 3, ref * 3, hdr=True)
    assert h1 == pytest.approx(0.0, abs=1e-7)
    with pytest.raises(InputError, match="LDR images must lie"):
        M.flip(ref * 2, ref, hdr=False)
    with pytest.raises(InputError, match="non-negative"):
        M.flip(-ref, ref, hdr=True)
    with pytest.raises(InputError, match=r"\(H, W, 3\)"):
        M.flip(ref[..., :2], ref[..., :2], hdr=False)


def test_ldr_pair_uses_the_truths_exposure():
    ref = np.full((8, 8, 3), 4.0, np.float32)
    e8, r8 = M.to_ldr(ref * 0.5, ref)
    assert r8.max() == pytest.approx(1.0)
    assert e8.max() == pytest.approx(1.055 * 0.5 ** (1 / 2.4) - 0.055, abs=1e-6)
    im = M.image_metrics(ref, ref, np.ones((8, 8)))
    assert im.psnr == pytest.approx(100.0) and im.ssim == pytest.approx(1.0) and im.flip_ldr == pytest.approx(0.0)


def test_map_errors_by_hand():
    rng = np.random.default_rng(2)
    G = rng.uniform(-1, 1, (8, 8, 3))
    mask = np.ones((8, 8))
    mask[0] = 0
    e = M.map_errors(G + 0.01, G, mask, scale_m=0.12)
    assert e.geo_rmse == pytest.approx(0.01, rel=1e-9)
    assert e.geo_rmse_mm == pytest.approx(0.01 * 0.12 * 1000, rel=1e-9)
    # normals tilted by 10 degrees about x, albedo 10 % high, specular 20 % low
    T = np.zeros((4, 4, 7))
    T[..., :3] = 0.5
    T[..., 5] = 1.0
    T[..., 6] = 0.8
    E = T.copy()
    E[..., :3] *= 1.1
    E[..., 4] = -math.sin(math.radians(10))
    E[..., 5] = math.cos(math.radians(10))
    E[..., 6] *= 0.8
    e = M.map_errors(G, G, mask, 0.1, E, T)
    assert e.geo_rmse == 0.0
    assert e.normal_deg == pytest.approx(10.0, abs=1e-6)
    assert e.albedo_rel == pytest.approx(0.1, abs=1e-9)
    assert e.specular_rel == pytest.approx(0.2, abs=1e-9)
