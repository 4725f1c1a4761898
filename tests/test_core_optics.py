"""diffcap.core.optics: closed forms, and the other forms of the same optics checked against it --
Mitsuba's own (``mi.fresnel_polarized``, ``mi.MicrofacetDistribution``, used by the fast
renderer's kernel) and the fused recovery kernels' Dr.Jit transcription.

Tolerances: float32 evaluation against float64 numpy, 1e-5 relative (measured <= 1e-6 except
GGX D near its peak, whose algebra differs between the two forms).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from diffcap.core import optics

ETA = 1.4


def test_fresnel_closed_forms():
    # normal incidence: R = ((eta - 1) / (eta + 1))^2 for both waves; grazing: total reflection
    Rs, Rp = optics.fresnel_sp(np.array([1.0, 0.0]), ETA)
    r0 = ((ETA - 1) / (ETA + 1)) ** 2
    np.testing.assert_allclose([Rs[0], Rp[0]], [r0, r0], rtol=1e-12)
    np.testing.assert_allclose([Rs[1], Rp[1]], [1.0, 1.0], rtol=1e-12)
    # Brewster's angle tan(theta_B) = eta: no p reflection, and r_p changes sign there
    cb = math.cos(math.atan(ETA))
    assert optics.fresnel_sp(np.array([cb]), ETA)[1][0] < 1e-20
    rp = optics.fresnel_amplitudes(np.array([cb - 0.05, cb + 0.05]), ETA)[1]
    assert rp[0] < 0 < rp[1]
    # energy: unpolarized transmission = the mean of the s- and p-fraction transmissions
    c = np.linspace(0.05, 1, 20)
    T = 0.5 * (optics.polarized_transmission(c, np.ones_like(c), ETA) + optics.polarized_transmission(c, 0 * c, ETA))
    np.testing.assert_allclose(T, 1 - optics.fresnel_dielectric(c, ETA), rtol=1e-12)


def test_ggx_is_normalized_and_smith_is_one_at_normal_incidence():
    # integral of D(h) cos(theta_h) over the hemisphere = 1 (midpoint rule in mu = cos theta_h)
    n = 200_000
    mu = (np.arange(n) + 0.5) / n
    for alpha in (0.1, 0.3, 0.6):
        assert abs(2 * math.pi * (optics.ggx_d(mu, alpha) * mu).sum() / n - 1) < 1e-3
        assert optics.smith_g1(np.array([1.0]), alpha)[0] == pytest.approx(1.0, abs=1e-12)
    assert optics.smith_g1(np.array([0.5]), 0.3, w_dot_h=np.array([-0.1]))[0] == 0.0


def test_analyzer_axes_are_perpendicular_and_follow_theta():
    rng = np.random.default_rng(1)
    d = optics.normalize(rng.normal(size=(50, 3)) + [0, 0, 3])
    up = np.array([0.0, 1.0, 0.0])
    a0, a90 = optics.analyzer_axes(d, up, 0.0), optics.analyzer_axes(d, up, 90.0)
    np.testing.assert_allclose(np.einsum("mi,mi->m", a0, d), 0, atol=1e-6)
    np.testing.assert_allclose(np.einsum("mi,mi->m", a0, a90), 0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(a0, axis=1), 1, atol=1e-6)
    # angle 0 is the Stokes frame x = d x up
    a = optics.analyzer_axes(np.array([[0.0, 0.0, 1.0]]), up, 0.0)[0]
    np.testing.assert_allclose(a, np.cross([0.0, 0.0, 1.0], up), atol=1e-7)
    # Malus: a field along a0 passes cos^2 of the angle through an analyzer at theta
    for th in (0.0, 30.0, 60.0):
        np.testing.assert_allclose(optics.analyzer_projection(a0, optics.analyzer_axes(d, up, th)),
                                   math.cos(math.radians(th)) ** 2, atol=1e-6)


@pytest.fixture(scope="module")
def mi(mi_rgb):
    import mitsuba

    return mitsuba


def _cases():
    rng = np.random.default_rng(0)
    cos = np.concatenate([[0.0, 1e-3, 1.0], rng.uniform(0, 1, 200)])
    return cos


def test_numpy_fresnel_matches_mitsuba_fresnel_polarized(mi):
    import drjit as dr

    cos = _cases()
    a_s, a_p = mi.fresnel_polarized(mi.Float(cos.astype(np.float32)), ETA)[:2]
    rs, rp = optics.fresnel_amplitudes(cos.astype(np.float32).astype(np.float64), ETA)
    np.testing.assert_allclose(np.array(dr.real(a_s)), rs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.array(dr.real(a_p)), rp, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.array(mi.fresnel(mi.Float(cos.astype(np.float32)), ETA)[0]),
                               optics.fresnel_dielectric(cos.astype(np.float32).astype(np.float64), ETA),
                               rtol=1e-5, atol=1e-6)


def test_numpy_ggx_and_smith_match_mitsuba_microfacet_distribution(mi):
    rng = np.random.default_rng(2)
    n = 300
    h = optics.normalize(rng.normal(size=(n, 3)) * [1, 1, 0.5] + [0, 0, 1.0]).astype(np.float32)
    w = optics.normalize(rng.normal(size=(n, 3)) + [0, 0, 0.3]).astype(np.float32)
    V = lambda a: mi.Vector3f(*[np.ascontiguousarray(a[:, i]) for i in range(3)])  # noqa: E731
    for alpha in (0.05, 0.15, 0.4):
        distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, False)
        hd = h.astype(np.float64)
        np.testing.assert_allclose(np.array(distr.eval(V(h))), optics.ggx_d(hd[:, 2], alpha), rtol=1e-5, atol=1e-7)
        want = optics.smith_g1(w[:, 2].astype(np.float64), alpha, w_dot_h=np.einsum("mi,mi->m", w, h))
        np.testing.assert_allclose(np.array(distr.smith_g1(V(w), V(h))), want, rtol=1e-5, atol=1e-7)


def test_fused_drjit_optics_match_numpy():
    from diffcap.recover.photometric import fused

    if not fused.available():
        pytest.skip("Dr.Jit's LLVM backend is not available here")
    dr, llvm = fused._jit()
    rng = np.random.default_rng(3)
    m = 400
    n = optics.normalize(rng.normal(size=(m, 3)) + [0, 0, 1.5]).astype(np.float32)
    v = optics.normalize(rng.normal(size=(m, 3)) + [0, 0, 1.5]).astype(np.float32)
    a = optics.analyzer_axes(-v, np.array([0.0, 1.0, 0.0]), 35.0)
    A = lambda x: llvm.Array3f(*[llvm.Float(np.ascontiguousarray(x[:, i])) for i in range(3)])  # noqa: E731
    cos = np.einsum("mi,mi->m", n, v)
    Rs, Rp = fused._fresnel_sp(dr, llvm.Float(cos), ETA)
    want_s, want_p = optics.fresnel_sp(cos.astype(np.float64), ETA)
    np.testing.assert_allclose(np.array(Rs), want_s, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.array(Rp), want_p, rtol=1e-5, atol=1e-7)
    for ana in (None, a):
        got = fused._exit_transmission(dr, A(n), A(v), ETA, None if ana is None else A(ana))
        want = optics.exit_transmission(n.astype(np.float64), v.astype(np.float64), ETA, ana)
        np.testing.assert_allclose(np.array(got), want, rtol=1e-5, atol=1e-6)
    # the kernels' analyzer axes of a polarized camera
    from diffcap.recover.photometric.samples import analyzer_axes
    from diffcap.stage import load_dome

    cam = load_dome("fastage").cameras_of("high_speed")[1]
    assert cam.polarizer_deg is not None
    got = fused._Camera(dr, llvm, cam).analyzer(dr, llvm, A(v))
    np.testing.assert_allclose(np.stack([np.array(c) for c in got], -1), analyzer_axes(cam, v), atol=1e-6)
