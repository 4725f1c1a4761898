"""Sensor model: exposure, shot + read noise statistics, quantization, seeding."""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.capture.camera_model import SensorConfig, noise_sigma, record
from diffcap.stage.dome import load_dome


@pytest.fixture(scope="module")
def cam():
    return load_dome("fastage_small").camera("hs00").scaled(0.05)


def test_ideal_sensor_records_radiance(cam):
    L = np.random.default_rng(0).uniform(0, 3, (20, 30, 3)).astype(np.float32)
    out = record(L, cam, SensorConfig(noise=False, quantize=False), (0,))
    assert np.allclose(out, L, rtol=1e-6)


def test_quantization_levels_and_clipping(cam):
    s = SensorConfig(saturation_radiance=2.0, noise=False, quantize=True)
    L = np.linspace(0, 3, 1000, dtype=np.float32).reshape(10, 100, 1)
    out = record(L, cam, s, (0,))
    step = 2.0 / (2 ** cam.bit_depth - 1)
    dn = out / step
    assert np.abs(dn - np.round(dn)).max() < 1e-3
    assert out.max() == pytest.approx(2.0, rel=1e-6)              # clipped at saturation
    below = L < 2.0
    assert np.abs(out - L)[below].max() <= step / 2 + 1e-6


def test_noise_mean_and_variance(cam):
    s = SensorConfig(saturation_radiance=4.0, noise=True, quantize=True)
    for level in (0.05, 1.0, 3.0):
        L = np.full((200, 200), level, np.float32)
        out = record(L, cam, s, (1, 2, 3))
        sig = float(noise_sigma(np.float32(level), cam, s))
        q = 4.0 / (2 ** cam.bit_depth - 1)
        n = L.size
        assert abs(out.mean() - level) < 4 * sig / np.sqrt(n) + q / 2
        var_expect = sig ** 2 + q ** 2 / 12
        assert abs(out.var() / var_expect - 1) < 0.05            # chi^2 spread for 40k samples ~ 0.7 %


def test_noise_is_seeded_by_key(cam):
    s = SensorConfig()
    L = np.full((16, 16, 3), 0.7, np.float32)
    a = record(L, cam, s, (0, 1, 2, 3))
    assert np.array_equal(a, record(L, cam, s, (0, 1, 2, 3)))
    assert not np.array_equal(a, record(L, cam, s, (0, 1, 2, 4)))


def test_nan_radiance_is_rejected(cam):
    L = np.zeros((4, 4, 3), np.float32)
    L[1, 1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        record(L, cam, SensorConfig(), (0,))
