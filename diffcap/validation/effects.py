"""Effects the fast renderer leaves out, measured with the reference renderer: inter-reflection per facial region.

The fast renderer is direct light only. The reference renderer (diffcap.capture.reference:
polarizer sheets, stokes + volpath) adds inter-reflections with ``max_depth > 2`` (light from
the nose onto the cheeks, inside the eye sockets, between the lips). This module renders the
same lighting condition at ``max_depth = 2`` and at a deeper ``max_depth`` and reports, per
facial region (diffcap.performer.regions, from the performer's landmarks), the extra radiance
``(I_deep - I_direct) / I_direct`` on skin pixels. Reads the performer run (ground truth): this is
validation, not recovery.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RegionEffect:
    """Inter-reflection in one region: ``extra`` = sum(I_deep - I_direct) / sum(I_direct); ``pixels`` counted."""

    region: str
    extra: float
    pixels: int


def interreflection_by_region(dome, camera, content, positions_of_landmarks: np.ndarray, spec, *, spp: int = 16,
                              depth: int = 4, seed: int = 0, min_weight: float = 0.5,
                              regions=("nose", "cheeks", "under_eyes", "lips", "forehead", "chin")) -> list[RegionEffect]:
    """Extra radiance from inter-reflection per region, one camera and lighting condition (S0, no analyzer).

    Args:
        content: the performer's :class:`~diffcap.capture.content.SceneContent` at one time.
        positions_of_landmarks: float (68, 3) the 68 landmarks on that mesh, metres.
        spec: the lighting condition (e.g. ``SubframeSpec("full", "lat")``).
        depth: the deeper volpath depth (2 = direct only).
        min_weight: a pixel belongs to a region where its region weight exceeds this.

    Returns:
        One :class:`RegionEffect` per region, plus ``"skin"`` (all skin pixels). Switches Mitsuba's
        variant (mono polarized for the reference, rgb for the truth buffers).
    """
    from ..capture.fast import render_gt
    from ..capture.reference import render_reference
    from ..core import mitsuba_env
    from ..performer.regions import region_weights

    mitsuba_env.init("rgb")
    gt = render_gt(dome, camera, content, spp=1, specs=[])
    mitsuba_env.init("mono_polarized")
    kw = dict(spp=spp, seed=seed, analyzer_deg=None)
    I2 = render_reference(dome, camera, content, spec, max_depth=2, **kw)["image"][..., 0].astype(np.float64)
    Id = render_reference(dome, camera, content, spec, max_depth=depth, **kw)["image"][..., 0].astype(np.float64)
    skin = (gt["part"] == 1) & (gt["alpha"] > 0.99) & (I2 > 0)
    w = region_weights(gt["position"][skin].reshape(-1, 3), np.asarray(positions_of_landmarks, np.float64),
                       names=tuple(regions))
    out = []
    for name in regions:
        sel = np.zeros_like(skin)
        sel[skin] = w[name] > min_weight
        out.append(RegionEffect(name, float((Id[sel] - I2[sel]).sum() / max(I2[sel].sum(), 1e-30)), int(sel.sum())))
    out.append(RegionEffect("skin", float((Id[skin] - I2[skin]).sum() / max(I2[skin].sum(), 1e-30)), int(skin.sum())))
    return out


@dataclass(frozen=True)
class RegionNormals:
    """Inter-reflection's effect on the recovered normals of one region (diffuse-normal source, degrees).

    Fields:
        region: region name (``"skin"``: every skin pixel); pixels: pixels counted.
        extra: sum(I_deep - I_direct) / sum(I_direct) of the cross group's full pattern.
        error_direct, error_deep: mean output-normal error against the truth, recovered from the
            direct-light images and from the same images plus the reference's inter-reflected light.
        change: mean angle between the two recovered normals.
    """

    region: str
    pixels: int
    extra: float
    error_direct: float
    error_deep: float
    change: float


def _stacks(images: dict, cross: str, parallel: str) -> tuple[np.ndarray, np.ndarray]:
    from ..recover.photometric.samples import PATTERNS

    return tuple(np.stack([images[(p, g)] for p in PATTERNS]).astype(np.float32) for g in (cross, parallel))


def interreflection_normals(dome, camera, content, mesh, positions_of_landmarks: np.ndarray, ctx, *,
                            spp: int = 4, depth: int = 4, seed: int = 0, min_weight: float = 0.5,
                            regions=("nose", "cheeks", "under_eyes", "lips", "forehead", "chin")) -> list[RegionNormals]:
    """What inter-reflection does to the recovered normals, per facial region (one camera).

    The fast renderer's noise-free images of the 14 photometric conditions (one ray per pixel
    centre, so the truth buffers see the same points) are recovered as they are and with the
    inter-reflected light added: the reference renderer's ``max_depth = depth`` image minus its
    ``max_depth = 2`` image of the same seed (same direct-light paths, so the difference is the
    indirect light and its Monte Carlo noise), scaled by the ratio of the fast to the reference
    direct light over the skin (both are radiance; the ratio absorbs their sampling difference).

    Args:
        content: the performer's :class:`~diffcap.capture.content.SceneContent`; mesh: the same
            geometry as a :class:`~diffcap.core.structures.Mesh` (positions, shadow rays).
        positions_of_landmarks: float (68, 3) the landmarks on that mesh, metres.
        ctx: the recovery :class:`~diffcap.recover.photometric.samples.Context` (its config's groups,
            shadowing and normal source are used).
        spp: reference samples per pixel; depth: the deeper ``max_depth``.

    Returns:
        One :class:`RegionNormals` per region, then ``"skin"``. Switches Mitsuba's variant (RGB for
        the fast renderer and shadow rays, RGB polarized for the reference) and leaves it at RGB.
    """
    from ..capture.fast import FastRenderer
    from ..capture.reference import render_reference
    from ..core import mitsuba_env
    from ..performer.regions import region_weights
    from ..recover.photometric.normals import angle_deg
    from ..recover.photometric.pipeline import recover_image, surface_image
    from .synthetic import photometric_specs

    rc = ctx.cfg
    specs = photometric_specs((rc.cross_group, rc.parallel_group))
    mitsuba_env.init("rgb")
    res = FastRenderer(dome, camera, content, spp=1, pixel_centres=True).render(specs, gt=True)
    gt = res["gt"]
    fast = {k: res["diffuse"][k] + res["specular"][k] for k in res["diffuse"]}
    skin = (gt["part"] == 1) & (gt["alpha"] > 0.99)
    mitsuba_env.init("polarized")
    extra = {}
    for s in specs:
        kw = dict(spp=spp, seed=seed)
        direct = render_reference(dome, camera, content, s, max_depth=2, **kw)["image"].astype(np.float64)
        deep = render_reference(dome, camera, content, s, max_depth=depth, **kw)["image"].astype(np.float64)
        scale = float(fast[(s.pattern, s.group)][skin].sum()) / max(float(direct[skin].sum()), 1e-30)
        extra[(s.pattern, s.group)] = (scale * (deep - direct)).astype(np.float32)
    mitsuba_env.init("rgb")
    pos, mask, nrm = surface_image(camera, mesh, "numpy", normals=True)
    v = -camera.pixel_rays().astype(np.float32)
    ok = skin & mask & (np.einsum("hwi,hwi->hw", gt["normal"], v) > 0.1)
    est = {}
    for name, imgs in (("direct", fast), ("deep", {k: fast[k] + extra[k] for k in fast})):
        cross, par = _stacks(imgs, rc.cross_group, rc.parallel_group)
        est[name] = recover_image(camera, cross, par, pos, ok, ctx, "numpy", mesh, nrm)["normal"]
    e0 = angle_deg(est["direct"], gt["normal"])
    e1 = angle_deg(est["deep"], gt["normal"])
    dn = angle_deg(est["direct"], est["deep"])
    full = (fast[("full", rc.cross_group)].mean(-1), extra[("full", rc.cross_group)].mean(-1))
    w = region_weights(gt["position"][ok].reshape(-1, 3), np.asarray(positions_of_landmarks, np.float64),
                       names=tuple(regions))
    out = []
    for name in (*regions, "skin"):
        sel = ok.copy()
        if name != "skin":
            sel[ok] = w[name] > min_weight
        n = int(sel.sum())
        mean = (lambda a: float(a[sel].mean()) if n else float("nan"))  # noqa: E731
        out.append(RegionNormals(name, n, float(full[1][sel].sum() / max(full[0][sel].sum(), 1e-30)),
                                 mean(e0), mean(e1), mean(dn)))
    return out


def capture_interreflection(cap, run, f: int, rcfg, sweeps) -> list[dict]:
    """:func:`interreflection_normals` on a capture's performer at frame ``f`` (rows as dicts for metrics.json).

    Args:
        cap: :class:`~diffcap.capture.truth.CaptureTruth`; run: its performer run.
        rcfg: the recovery's :class:`~diffcap.recover.photometric.samples.RecoveryConfig`.
        sweeps: the :class:`~diffcap.validation.sweeps.SweepConfig` (camera scale, spp, depth).

    The first high-speed camera of the capture's dome at ``sweeps.camera_scale``. Returns [] when
    the face model has no 68 landmarks (no regions).
    """
    from dataclasses import asdict

    from ..capture.content import performer_source
    from ..core import mitsuba_env
    from ..recover.photometric.samples import Context

    lm = np.asarray(run.model.landmarks)
    if lm.shape != (68,) or (lm < 0).any():
        return []
    t = cap.frame_time(f)
    maps = run.maps(int(cap.frame_info(f).get("performer_maps_frame", 0)))
    mesh = run.mesh_at(t)
    cam = cap.dome.cameras_of("high_speed")[0].scaled(sweeps.camera_scale)
    mitsuba_env.init("rgb")
    ctx = Context.build(cap.dome, rcfg)
    rows = interreflection_normals(cap.dome, cam, performer_source(run, maps=maps)(t), mesh, mesh.positions[lm], ctx,
                                   spp=sweeps.interreflection_spp, depth=sweeps.interreflection_depth)
    return [{**asdict(r), "camera": cam.name, "frame": int(f), "spp": int(sweeps.interreflection_spp),
             "depth": int(sweeps.interreflection_depth)} for r in rows]
