"""diffcap.recover.photometric.patternfit: the seven pattern images fitted to full = gx + gxc = gy + gyc = gz + gzc.

- images that satisfy the constraint come back unchanged;
- the closed-form (arrowhead) solve equals a generic weighted least-squares solve;
- on Poisson images the fitted differences g_a stay unbiased and their variance drops below the
  plain differences' (measured: 0.52 of it at g/T = 0.8, where the bound with T known is 1 - 0.8^2 = 0.36).
"""
from __future__ import annotations

import numpy as np
import pytest

from diffcap.recover.photometric import patternfit as pf


def _images(T, g):
    """(7, M) noise-free pattern images (full, gx, gy, gz, gxc, gyc, gzc) of totals T (M,) and differences g (3, M)."""
    return np.concatenate([T[None], 0.5 * (T[None] + g), 0.5 * (T[None] - g)], 0)


def test_consistent_images_pass_unchanged():
    rng = np.random.default_rng(0)
    T = rng.uniform(0.2, 2.0, 500)
    g = rng.uniform(-0.6, 0.6, (3, 500)) * T
    y = _images(T, g)[..., None].astype(np.float32)
    np.testing.assert_allclose(pf.fit_patterns(y), y, rtol=2e-6, atol=1e-7)


def test_closed_form_matches_generic_weighted_least_squares():
    rng = np.random.default_rng(1)
    y = rng.uniform(0.1, 1.0, (7, 40))
    w = rng.uniform(0.5, 3.0, (7, 40))
    T, g = pf._solve(y, w)
    A = np.zeros((7, 4))
    A[0, 0] = 1.0
    for a in range(3):
        A[1 + a, 0] = A[4 + a, 0] = 0.5
        A[1 + a, 1 + a], A[4 + a, 1 + a] = 0.5, -0.5
    for m in range(40):
        sw = np.sqrt(w[:, m])
        x = np.linalg.lstsq(A * sw[:, None], y[:, m] * sw, rcond=None)[0]
        np.testing.assert_allclose([T[m], *g[:, m]], x, rtol=1e-10, atol=1e-12)


def test_poisson_differences_unbiased_with_lower_variance():
    rng = np.random.default_rng(2)
    M = 40000
    T = np.full(M, 2000.0)  # electrons in the full pattern
    g = np.stack([np.full(M, 1600.0), np.full(M, -400.0), np.zeros(M)])
    y = rng.poisson(_images(T, g)).astype(np.float64)[..., None]
    fit = pf.fit_patterns(y)[..., 0].astype(np.float64)
    gx_plain = y[1, :, 0] - y[4, :, 0]
    gx_fit = fit[1] - fit[4]
    # unbiased: the means agree with the truth within 5 standard errors
    assert abs(gx_fit.mean() - 1600.0) < 5 * gx_fit.std() / np.sqrt(M)
    assert abs((fit[0] - 2000.0).mean()) < 5 * fit[0].std() / np.sqrt(M)
    # the plain difference has variance T (= 2000); the weighted fit, for g/T = 0.8, about 2000 (1 - 0.8^2) = 720
    # at an exactly known T and a bit more with T estimated from the same seven images
    ratio = gx_fit.var() / gx_plain.var()
    assert 0.36 < ratio < 0.75, ratio
    # the fit satisfies the constraint exactly
    np.testing.assert_allclose(fit[1] + fit[4], fit[0], rtol=1e-5)


def test_rejects_wrong_shape():
    with pytest.raises(ValueError, match="7"):
        pf.fit_patterns(np.zeros((6, 3, 3), np.float32))
