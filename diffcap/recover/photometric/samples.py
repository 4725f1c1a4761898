"""Per-sample photometric recovery: polarized pattern values at M points -> PBR quantities.

One function, :func:`recover_samples`, shared by the image-space (per camera) and the UV-space
(merged) paths. Inputs are the 7 patterns (``synthetic.PATTERNS`` order: full, gx, gy, gz, gxc,
gyc, gzc) seen through the cross group and the parallel group, sampled at M points whose
positions p and view directions v are known (from geometry and calibration).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...core import optics
from ...core.optics import exit_transmission
from . import albedo as alb
from . import normals as nrm
from . import specular as spm
from .patternfit import fit_patterns
from .separation import SeparationConfig, separate

PATTERNS = ("full", "gx", "gy", "gz", "gxc", "gyc", "gzc")
"""pattern order of every (7, ...) array in diffcap.recover"""


@dataclass(frozen=True)
class RecoveryConfig:
    """Photometric recovery settings (``[recovery]`` table of an eval preset)."""

    separation: SeparationConfig = field(default_factory=SeparationConfig)
    """analyzer model of the diffuse/specular separation"""
    cross_group: str = "lat"
    """polarization group whose images are cross-polarized for the high-speed cameras"""
    parallel_group: str = "lon"
    """polarization group whose images are parallel-polarized"""
    table_grid: int = 64
    """octahedral resolution of the dome response table"""
    led_model: str = "disk"
    """LED emission model of the response table: 'point' (isotropic) or 'disk' (cosine toward the centre)"""
    led_transmission: float = 0.5
    """fraction of an LED's radiant intensity its polarizer passes (ideal linear polarizer: 0.5)"""
    diffuse_fresnel: bool = True
    """diffuse light crosses a smooth dielectric surface of IOR ``ior`` in and out (Mitsuba pplastic / capture.fast),
    with polarization-dependent transmission in (so the two groups' diffuse differ; separation corrects it)"""
    iterations: int = 4
    """near-field and shadowing correction steps of the diffuse-normal inversion after the inverse-table start
    (0 = Ma et al.'s closed form)"""
    shadowing: bool = True
    """self-shadowing: cast a shadow ray from every point to every LED against the frame's geometry and invert the
    response of the LEDs the point sees (diffcap.recover.photometric.visibility; diffuse and 'dome' specular). Runs
    on the numpy path (the fused Dr.Jit kernels have no shadow rays) and needs a Mitsuba variant"""
    near_field: bool = True
    """correct for the finite dome radius (first order in p/R for diffuse, exact reflection for specular)"""
    alpha_ref: float = 0.3
    """GGX roughness of the reference lobe in the specular-intensity normalization"""
    ior: float = 1.4
    """index of refraction of the reference specular lobe (skin)"""
    normal_source: str = "diffuse"
    """'specular', 'diffuse' (green channel), 'diffuse_mean' (the diffuse normal of the channel-mean images: with
    shot noise the best combination of channels that share a normal, i.e. without subsurface blur differences;
    albedo then uses it in every channel) or 'blend' (specular where it is trusted, else diffuse)"""
    spec_min_wz: float = 0.25
    """specular normals are trusted where the reflected LED direction has w_z above this (away from the dome's rim)"""
    min_irradiance: float = 0.05
    """albedo is left 0 where the predicted radiance for rho = 1 is below this fraction of the frontal one"""
    spec_min_ratio: float = 0.03
    """... and where the specular full-on radiance exceeds this fraction of the diffuse"""
    specular_model: str = "dome"
    """specular normals and intensity from the dome's LED-by-LED response to the reference lobe
    (diffcap.recover.photometric.specular): 'dome' (the capture's polarizers and analyzer: parallel minus
    cross group), 'dome_unpolarized' (ideal separation, unpolarized Fresnel: validation.synthetic's
    renders), or 'uniform' (closed forms: lobe centroid = mirror direction, uniform dome of radiance L_eq)"""
    specular_iterations: int = 2
    """Gauss-Newton steps of the specular-normal refinement ('dome' models; 3 dome evaluations each)"""
    spec_min_det: float = 0.2
    """('dome' models) specular normals are trusted where the determinant of d(predicted halfway)/d(normal)
    exceeds this (ramping to twice it): below it the measurement barely constrains the normal"""
    spec_min_coverage: float = 0.3
    """('dome' models) specular is trusted where the dome delivers at least this fraction (ramping to twice it)
    of the reference lobe's response under a full sphere of radiance L_eq (lobes cut by the dome's rim)"""

    pattern_fit: bool = False
    """fit each group's seven pattern images, per pixel and channel, to the constraint light obeys
    (full = gx + gxc = gy + gyc = gz + gzc), weighted by the shot-noise variance
    (diffcap.recover.photometric.patternfit): lower noise in the normals, nothing blurred"""

    def __post_init__(self):
        if self.normal_source not in ("specular", "diffuse", "diffuse_mean", "blend"):
            raise ValueError(f"normal_source must be specular, diffuse, diffuse_mean or blend, got {self.normal_source!r}")
        if self.specular_model not in ("dome", "dome_unpolarized", "uniform"):
            raise ValueError(f"specular_model must be dome, dome_unpolarized or uniform, got {self.specular_model!r}")
        if self.led_model not in ("point", "disk"):
            raise ValueError(f"led_model must be point or disk, got {self.led_model!r}")


@dataclass(frozen=True)
class Context:
    """What recovery needs from the dome, computed once per dome and config."""

    cfg: RecoveryConfig
    response: nrm.DomeResponse
    radius: float
    L_eq: float
    ratio: np.ndarray | None = None
    leds: tuple | None = None
    """(cross, parallel) :class:`specular.DomeLeds` for the 'dome' specular models"""
    group_leds: tuple | None = None
    """(cross, parallel) :class:`specular.DomeLeds`: the LEDs whose visibility recovery takes (:mod:`visibility`)"""

    @staticmethod
    def build(dome, cfg: RecoveryConfig = RecoveryConfig()) -> "Context":
        resp = nrm.dome_response(dome, cfg.cross_group, cfg.table_grid, cfg.led_model,
                                 fresnel_ior=cfg.ior if cfg.diffuse_fresnel else None)
        alb.directional_albedo_table(float(cfg.alpha_ref), float(cfg.ior))  # cached: tabulated once here
        ratio = None
        if cfg.diffuse_fresnel:
            ratio = nrm.group_ratio(dome, cfg.cross_group, cfg.parallel_group, cfg.table_grid, cfg.led_model, cfg.ior)
        group_leds = (spm.dome_leds(dome, cfg.cross_group), spm.dome_leds(dome, cfg.parallel_group))
        leds = group_leds if cfg.specular_model != "uniform" else None
        return Context(cfg, resp, float(dome.config.lights.radius), alb.equivalent_radiance(dome, cfg.parallel_group),
                       ratio, leds, group_leds)


@dataclass(frozen=True)
class Recovered:
    """Per-sample estimates (M samples).

    Fields:
        albedo: float32 (M, 3) diffuse albedo rho_d, linear RGB.
        specular: float32 (M,) specular intensity rho_s (1 = reference dielectric lobe).
        normal_diffuse: float32 (M, 3, 3) per-channel (R, G, B) diffuse normals, world frame.
        normal_specular: float32 (M, 3) specular normals, world frame.
        normal: float32 (M, 3) the output normal (``normal_source``).
        spec_conf: float32 (M,) in [0, 1], trust in the specular normal.
        diffuse_full: float32 (M, 3) separated diffuse radiance of the full pattern (no analyzer).
        specular_full: float32 (M, 3) separated specular radiance of the full pattern.
    """

    albedo: np.ndarray
    specular: np.ndarray
    normal_diffuse: np.ndarray
    normal_specular: np.ndarray
    normal: np.ndarray
    spec_conf: np.ndarray
    diffuse_full: np.ndarray
    specular_full: np.ndarray


def _channel_mean(x: np.ndarray) -> np.ndarray:
    """Mean over the last axis of (..., 3) float32 (``x.mean(-1)``'s sum order, without its reduction overhead)."""
    return (x[..., 0] + x[..., 1] + x[..., 2]) / np.float32(3)


def _smoothstep(x, a, b):
    t = np.clip((x - a) / max(b - a, 1e-9), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def analyzer_axes(camera, v: np.ndarray) -> np.ndarray | None:
    """World-space analyzer axes (M, 3) of ``camera`` for rays toward view directions v (M, 3)
    (:func:`diffcap.core.optics.analyzer_axes`); None if the camera has no polarizer."""
    if camera.polarizer_deg is None:
        return None
    return optics.analyzer_axes(-np.asarray(v, np.float32), -camera.R[1].astype(np.float32), camera.polarizer_deg)


def recover_samples(cross: np.ndarray, parallel: np.ndarray, v: np.ndarray, p: np.ndarray | None,
                    ctx: Context, analyzer: np.ndarray | None = None, visible: tuple | None = None) -> Recovered:
    """Recover albedo, specular intensity and normals at M points.

    Args:
        cross: float32 (7, M, 3) the 7 patterns through the cross group (``PATTERNS`` order).
        parallel: float32 (7, M, 3) the same through the parallel group.
        v: float32 (M, 3) unit directions from the points to the camera centre.
        p: float32 (M, 3) point positions, metres (None: distant-light approximation, p = 0).
        ctx: :class:`Context`.
        analyzer: float32 (M, 3) world analyzer axes (:func:`analyzer_axes`) for the polarized
            Fresnel exit factor, or None (unpolarized exit factor).
        visible: (cross, parallel) float32 (M, L) visibility of ``ctx.group_leds`` from each point
            (:func:`diffcap.recover.photometric.visibility.led_visibility`; needs p), or None: every
            LED lights every point (no self-shadowing).
    """
    cfg = ctx.cfg
    if cross.shape != parallel.shape or cross.ndim != 3 or cross.shape[0] != 7:
        raise ValueError(f"cross {cross.shape} / parallel {parallel.shape}: expected (7, M, 3) each")
    if cfg.pattern_fit:
        cross, parallel = fit_patterns(cross), fit_patterns(parallel)
    D, S = separate(cross, parallel, cfg.separation)
    if cfg.led_transmission != 1.0:
        D *= np.float32(1.0 / cfg.led_transmission)
        S *= np.float32(1.0 / cfg.led_transmission)
    mean = cfg.normal_source == "diffuse_mean"  # a fourth channel: the channel mean
    Dd = {name: np.concatenate([D[i], _channel_mean(D[i])[:, None]], 1) if mean else D[i]
          for i, name in enumerate(PATTERNS)}
    pn = p if cfg.near_field else None
    C = 4 if mean else 3
    shadowed = None if visible is None else _shadowed_diffuse(ctx, visible[0], p, C)
    nd, T = nrm.diffuse_normals(Dd, ctx.response, pn, cfg.iterations, full=True, shadowed=shadowed)  # (M, C, 3), (M, C)
    n_mean = nd[:, 3] if mean else None
    if mean:  # every channel's albedo at the mean normal
        nd, T = nd[:, :3], np.repeat(T[:, 3:4], 3, axis=1)
    n_diff = n_mean if mean else nd[:, 1]
    if ctx.ratio is not None:
        # the parallel group's diffuse differs from the cross group's by the ratio at the diffuse normal
        r = nrm.lookup_table(ctx.ratio, n_diff)  # (M, 7)
        S = separate(cross * r.T[:, :, None], parallel, cfg.separation)[1]
        if cfg.led_transmission != 1.0:
            S *= np.float32(1.0 / cfg.led_transmission)
    Sm = _channel_mean(S)
    Sg = {name: Sm[i] for i, name in enumerate(PATTERNS)}
    ns, w = nrm.specular_normals(Sg, v, p, ctx.radius, near_field=cfg.near_field)
    # albedo per channel with its own normal (T: predicted radiance for rho = 1 at that normal)
    if cfg.diffuse_fresnel:  # Fresnel transmission out toward the camera, through the analyzer
        T = T * (exit_transmission(n_mean, v, cfg.ior, analyzer)[:, None] if mean else
                 np.stack([exit_transmission(nd[:, c], v, cfg.ior, analyzer) for c in range(3)], -1))
    # where the dome barely lights the normal (or the exit Fresnel factor vanishes) the ratio is unstable
    T_min = np.float32(cfg.min_irradiance * float(ctx.response.table[..., 3].max()))
    rho = np.where(T > T_min, alb.albedo_from_full(D[0], T), 0.0).astype(np.float32)
    dg = _channel_mean(D[0])
    conf = (_smoothstep(w[:, 2], cfg.spec_min_wz, cfg.spec_min_wz + 0.15)
            * _smoothstep(Sg["full"] / np.maximum(dg, 1e-12), cfg.spec_min_ratio, 2 * cfg.spec_min_ratio))
    if ctx.leds is not None:  # refine where the closed-form checks leave any trust (the rest keeps conf 0)
        on = np.flatnonzero(conf > 0)
        det = np.zeros_like(conf)
        if on.size:
            ns = ns.copy()
            ns[on], det[on] = _dome_specular(ns[on], v[on], None if p is None else p[on], ctx,
                                             None if analyzer is None else analyzer[on],
                                             None if visible is None else (visible[0][on], visible[1][on]))
        conf = conf * _smoothstep(det, cfg.spec_min_det, 2 * cfg.spec_min_det)
    nref = ns if cfg.normal_source == "specular" else n_diff
    if cfg.normal_source == "blend":
        nref = nrm.normalize(conf[:, None] * ns + (1 - conf[:, None]) * n_diff)
    if ctx.leds is None:
        rho_s = alb.specular_intensity(np.maximum(Sg["full"], 0.0), nref, v, ctx.L_eq, cfg.alpha_ref, cfg.ior)
    else:
        rho_s, cover = _dome_intensity(Sg["full"], nref, v, p, ctx, analyzer, visible)
        conf = conf * _smoothstep(cover, cfg.spec_min_coverage, 2 * cfg.spec_min_coverage)
    return Recovered(rho, rho_s, nd, ns, nref.astype(np.float32), conf.astype(np.float32), D[0], S[0])


def _shadowed_diffuse(ctx: Context, vis: np.ndarray, p: np.ndarray, C: int):
    """The ``shadowed`` callable of :func:`normals.diffuse_normals`: what the cross group's hidden LEDs
    would add at normals (M C, 3), evaluated only on the samples that miss any LED."""
    cfg = ctx.cfg
    hidden = np.float32(1.0) - vis
    sel = np.flatnonzero(hidden.max(1) > 0)
    rows = (sel[:, None] * C + np.arange(C)[None, :]).ravel()
    h = np.repeat(hidden[sel], C, axis=0)
    pp = np.repeat(np.asarray(p, np.float32)[sel], C, axis=0)
    fres = cfg.ior if cfg.diffuse_fresnel else None

    def shadowed(n: np.ndarray) -> np.ndarray:
        out = np.zeros((len(n), 4), np.float32)
        if rows.size:
            out[rows] = nrm.shadowed_response(ctx.group_leds[0], h, n[rows], pp, cfg.led_model, fres)
        return out
    return shadowed


def _dome_specular(ns0: np.ndarray, v: np.ndarray, p: np.ndarray | None, ctx: Context, analyzer: np.ndarray | None,
                   visible: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(specular normals (M, 3) refined against the dome's LED-by-LED response (:mod:`specular`), det dh/dn (M,))."""
    cfg = ctx.cfg
    cross, par = ctx.leds
    if cfg.specular_model == "dome_unpolarized":
        cross, analyzer = None, None
    return spm.refine_specular_normals(ns0, v, p, ctx.radius, cross, par, analyzer, cfg.alpha_ref, cfg.ior,
                                       cfg.led_model, cfg.specular_iterations, visible=visible)


def _dome_intensity(S_full: np.ndarray, n: np.ndarray, v: np.ndarray, p: np.ndarray | None, ctx: Context,
                    analyzer: np.ndarray | None, visible: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rho_s (M,), lobe coverage (M,)) at normals n: measured over predicted full-pattern specular.

    Coverage: the predicted full-pattern specular over what a full sphere of radiance L_eq would give.
    """
    cfg = ctx.cfg
    cross, par = ctx.leds
    if cfg.specular_model == "dome_unpolarized":
        cross, analyzer = None, None
    pp = np.zeros_like(n) if p is None else p
    full = spm.separated_response(cross, par, n.astype(np.float32), v, pp, analyzer, cfg.alpha_ref, cfg.ior,
                                  cfg.led_model, visible)[0]
    a1 = float(alb.directional_albedo(np.ones(1), cfg.alpha_ref, cfg.ior)[0])
    uni = np.float32(ctx.L_eq) * alb.directional_albedo(np.einsum("mi,mi->m", n, v), cfg.alpha_ref, cfg.ior)
    rho_s = spm.specular_intensity_dome(np.maximum(S_full, 0.0), full, np.float32(0.05 * ctx.L_eq * a1))
    return rho_s, (full / np.maximum(uni, 1e-20)).astype(np.float32)
