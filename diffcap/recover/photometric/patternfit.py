"""Sensor-noise weighted fit of one group's seven pattern images to the constraint light obeys.

Light transport is linear in the LED intensities and every gradient pattern and its complement
add up to the full pattern (``(1 + w)/2 + (1 - w)/2 = 1`` for every LED), so for *any* surface
(shadows, inter-reflection, subsurface scattering included) the noise-free images of one group
satisfy::

    full = gx + gxc = gy + gyc = gz + gzc

Seven images measure four numbers per pixel and channel: ``T`` (the full pattern) and the three
differences ``g_a = I_ga - I_gac``. With shot noise the images' variances differ (variance grows
with the signal), and the weighted least-squares estimate of ``(T, g)`` under the constraint has a
lower variance than the plain differences (for ``|g_a| / T`` near 1 the dim complement image is
the precise one). :func:`fit_patterns` returns the seven images the fit predicts; recovery then
reads them as it reads measured ones. Nothing is smoothed across pixels: each pixel's own
exposures are combined, weighted by the sensor model's variance.

Noise model: variance proportional to the expected value (Poisson shot noise of the recorded
electrons; the constant read-noise and quantization terms are neglected, as they only matter for
pixels at a few electrons). The expected values come from the unweighted fit (weights from the
noisy measurements themselves would favour the images that happen to read low), then the weighted
fit is repeated ``iterations`` times with weights from its own prediction.

Arrays: ``(7, M, C)`` in ``samples.PATTERNS`` order (full, gx, gy, gz, gxc, gyc, gzc).
"""
from __future__ import annotations

import numpy as np


def _solve(y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares of the pattern model; y, w: (7, ...) images and weights -> (T, g (3, ...)).

    The normal matrix is an arrowhead: T couples to each g_a, the g_a not to each other, so it is
    solved in closed form (a Schur complement on T).
    """
    w0 = w[0]
    wp, wm = w[1:4], w[4:7]
    yp, ym = y[1:4], y[4:7]
    s = 0.25 * (wp + wm)  # g_a g_a
    c = 0.25 * (wp - wm)  # T g_a
    A = w0 + s.sum(0)  # T T
    bT = w0 * y[0] + 0.5 * (wp * yp + wm * ym).sum(0)
    bg = 0.5 * (wp * yp - wm * ym)
    s = np.maximum(s, 1e-30)
    T = (bT - (c * bg / s).sum(0)) / np.maximum(A - (c * c / s).sum(0), 1e-30)
    g = (bg - c * T[None]) / s
    return T, g


def _images(T: np.ndarray, g: np.ndarray) -> np.ndarray:
    return np.concatenate([T[None], 0.5 * (T[None] + g), 0.5 * (T[None] - g)], 0)


def fit_patterns(images: np.ndarray, iterations: int = 2, floor: float = 1e-3) -> np.ndarray:
    """The seven pattern images (7, M, C) projected onto the pattern constraint, shot-noise weighted.

    Args:
        images: float32 (7, M, C) one group's pattern images (recorded radiance, any linear units).
        iterations: weighted refits after the unweighted start (0: the unweighted projection).
        floor: the expected value used in a weight is at least ``floor`` times that sample's full
            pattern (keeps dark complement images from dominating on their own noise).

    Returns:
        float32 (7, M, C) images that satisfy the constraint exactly.
    """
    y = np.asarray(images, np.float64)
    if y.ndim < 2 or y.shape[0] != 7:
        raise ValueError(f"fit_patterns: expected (7, ...) pattern images, got {y.shape}")
    T, g = _solve(y, np.ones_like(y))
    for _ in range(int(iterations)):
        mu = _images(T, g)
        lo = floor * np.maximum(T, 0.0)[None]
        w = 1.0 / np.maximum(np.maximum(mu, lo), 1e-20)
        T, g = _solve(y, w)
    return _images(T, g).astype(np.float32)
