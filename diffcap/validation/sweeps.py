"""Sweeps that explain the recovery errors, on small sphere renders (:mod:`.synthetic`).

Each sweep renders a sphere of known albedo/specular in the dome with the capture's renderer
(disk LEDs behind polarizers, Fresnel coat, the camera's analyzer; one ray per pixel centre),
recovers it in image space with the default recovery settings and the exact surface points, and
reports the errors against the rendered truth:

- ``roughness``: specular-normal error and specular-intensity bias vs the GGX alpha (the
  reference lobe of the intensity normalization stays at ``alpha_ref``);
- ``dome_radius``: diffuse/specular normal and albedo errors vs the dome radius, with and without
  the near-field correction (distant-light assumption error grows as p/R);
- ``motion``: a textured sphere moving during the 1/24 s interval, errors with no alignment and
  with optical-flow alignment to the reference slot;
- ``view_angle`` is computed from the real capture in :mod:`validate` (errors binned by n.v).

Mitsuba must be initialised (``mitsuba_env.init("rgb")``).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import synthetic as sy
from ..capture.materials import SurfaceMaterial
from ..recover.photometric.samples import Context, RecoveryConfig
from ..recover.photometric.normals import angle_deg
from ..recover.photometric.pipeline import recover_image


def sphere_material(albedo=(0.6, 0.45, 0.35), specular: float = 1.0, roughness: float = 0.15) -> SurfaceMaterial:
    """The sweeps' sphere: a skin-coloured albedo, rho_s = 1, IOR 1.4 (the recovery's reference lobe)."""
    return SurfaceMaterial(albedo=albedo, specular=specular, roughness=roughness, ior=1.4)


@dataclass(frozen=True)
class SweepConfig:
    """Which sweeps ``diffcap validate`` runs and at what size (``[sweeps]`` table)."""

    enabled: tuple[str, ...] = ("roughness", "dome_radius", "motion", "subsurface")
    """sweeps to run ('roughness', 'dome_radius', 'motion', 'subsurface'; 'interreflection': on the capture's
    performer, diffcap.validation.effects, minutes of reference rendering); empty: none"""
    camera_scale: float = 0.03125
    """high-speed camera scale of the sweep renders (1/32: 128 x 72 pixels)"""
    roughness: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.45)
    """GGX alphas of the roughness sweep"""
    dome_radius: tuple[float, ...] = (0.8, 1.2, 1.6, 2.4, 4.0)
    """dome radii (metres) of the radius sweep"""
    speeds: tuple[float, ...] = (0.0, 0.15, 0.3)
    """head speeds (m/s, along +x) of the motion sweep"""
    flow_methods: tuple[str, ...] = ("none", "dis")
    """alignment methods compared in the motion sweep"""
    subsurface_mfp: tuple[float, ...] = (0.0, 1.0, 4.0)
    """subsurface sweep: mean free path of the skin medium as a multiple of Jensen's skin1 (0 = no
    subsurface scattering), on a bumpy (normal-mapped) sphere; the fast renderer's screen-space diffusion"""
    dome: str = "fastage"
    """dome preset of the sweeps"""
    interreflection_spp: int = 64
    """'interreflection': reference-renderer samples per pixel (28 renders: 14 conditions at two depths; at 1/32
    size their time is mostly scene loading: 4, 16 and 64 spp each took 3-4 min on the loaded 2-core box)"""
    interreflection_depth: int = 4
    """'interreflection': the reference's deeper volpath ``max_depth`` (2 = direct light only)"""


def sphere_errors(dome, camera, mat: SurfaceMaterial, cfg: RecoveryConfig = RecoveryConfig(), radius: float = 0.1,
                  rendered=None) -> dict[str, float]:
    """Render (or reuse ``rendered``) a static sphere, recover it, return error statistics."""
    r = rendered if rendered is not None else sy.render_view(dome, camera, radius, mat)
    ctx = Context.build(dome, cfg)
    mask = r["mask"] > 0.5
    est = recover_image(camera, r["cross"], r["parallel"], r["position"], mask, ctx)
    return image_errors(est, r["normal"], mask, albedo=np.asarray(mat.albedo, np.float32), specular=mat.specular)


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "n": 0}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "n": int(x.size)}


def image_errors(est: dict, gt_normal: np.ndarray, mask: np.ndarray, albedo=None, specular=None,
                 spec_conf_min: float = 0.5) -> dict:
    """Angular (degrees) and relative errors of image-space estimates against truth on ``mask``."""
    m = mask & (est["mask"] > 0)
    out = {}
    for ch in "rgb":
        out[f"diffuse_normal_{ch}_deg"] = _stats(angle_deg(est[f"normal_diffuse_{ch}"][m], gt_normal[m]))
    ms = m & (est["spec_conf"] > spec_conf_min)
    out["specular_normal_deg"] = _stats(angle_deg(est["normal_specular"][ms], gt_normal[ms]))
    out["specular_trusted_fraction"] = float(ms.sum() / max(m.sum(), 1))
    out["normal_deg"] = _stats(angle_deg(est["normal"][m], gt_normal[m]))
    if albedo is not None:
        a = np.broadcast_to(np.asarray(albedo, np.float32), est["albedo"].shape)[m]
        rel = est["albedo"][m] / np.maximum(a, 1e-6) - 1.0
        out["albedo_rel"] = {c: {**_stats(np.abs(rel[:, i])), "bias": float(rel[:, i].mean())} for i, c in enumerate("RGB")}
    if specular is not None:
        s = np.broadcast_to(np.asarray(specular, np.float32), est["specular"].shape)[ms]
        rel = est["specular"][ms] / np.maximum(s, 1e-6) - 1.0
        out["specular_rel"] = {**_stats(np.abs(rel)), "bias": float(rel.mean()) if rel.size else float("nan")}
    return out


def roughness_sweep(dome, camera, alphas) -> list[dict]:
    """Errors vs GGX alpha (albedo 0.5 grey-ish sphere, rho_s = 1)."""
    rows = []
    for a in alphas:
        e = sphere_errors(dome, camera, sphere_material(roughness=float(a)))
        rows.append({"alpha": float(a), **e})
    return rows


def radius_sweep(dome_preset: str, camera_scale: float, radii) -> list[dict]:
    """Errors vs dome radius, near-field correction on and off (same render for both)."""
    from ..stage.dome import load_dome

    rows = []
    for R in radii:
        dome = load_dome(dome_preset, {"lights": {"radius": float(R)}})
        cam = dome.cameras_of("high_speed")[0].scaled(camera_scale)
        mat = sphere_material(roughness=0.15)
        r = sy.render_view(dome, cam, 0.1, mat)
        for nf in (True, False):
            e = sphere_errors(dome, cam, mat, replace(RecoveryConfig(), near_field=nf), rendered=r)
            rows.append({"radius_m": float(R), "near_field": nf, **e})
    return rows


def noise_texture(size: int = 256, seed: int = 0) -> np.ndarray:
    """float32 (size, 2 size, 3) smooth random albedo in [0.25, 0.75] (trackable by optical flow)."""
    import cv2

    rng = np.random.default_rng(seed)
    base = rng.random((size // 8, size // 4, 3)).astype(np.float32)
    t = cv2.resize(base, (2 * size, size), interpolation=cv2.INTER_CUBIC)
    return np.clip(0.25 + 0.5 * t, 0.05, 0.95).astype(np.float32)


def motion_errors(dome, camera, rendered: dict, mat: SurfaceMaterial, method: str) -> dict:
    """Image-space errors of a moving render after alignment ``method``."""
    import cv2

    from ..recover.photometric.flow import align_subframes
    from ..recover.photometric.views import pattern_stacks

    imgs = align_subframes(rendered["images"], dome, method)
    cross, par = pattern_stacks(imgs, dome)
    ctx = Context.build(dome, RecoveryConfig())
    mask = rendered["mask"] > 0.5
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    est = recover_image(camera, cross, par, rendered["position"], mask, ctx)
    e = image_errors(est, rendered["normal"], inner, albedo=rendered["albedo"], specular=mat.specular)
    return e


def motion_sweep(dome, camera, speeds, methods) -> list[dict]:
    """Errors vs head speed with each alignment method (textured sphere, rho_s = 1, alpha 0.2)."""
    mat = sphere_material(albedo=noise_texture(), roughness=0.2)
    rows = []
    for sp in speeds:
        r = sy.render_moving(dome, camera, mat, (float(sp), 0.0, 0.0))
        for m in methods:
            rows.append({"speed_m_s": float(sp), "flow": m, **motion_errors(dome, camera, r, mat, m)})
    return rows


def bump_normal_map(size: int = 256, amplitude: float = 0.6, seed: int = 1) -> np.ndarray:
    """float32 (size, 2 size, 3) tangent-space normals (OpenGL Y+) of a smooth random height field (features ~8 texels)."""
    h = noise_texture(size, seed)[..., 0]
    gy, gx = np.gradient(h * amplitude * size / 8.0)
    n = np.stack([-gx, gy, np.ones_like(h)], -1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def subsurface_sweep(dome, camera, mfp_scales) -> list[dict]:
    """Errors of a bumpy sphere (skin lobe alpha 0.35) with the skin's light diffused below the surface.

    Each row: the mean free path as a multiple of skin1's (0: Lambertian), the diffuse and
    specular normal errors against the bumpy shading normal: Ma et al. 2007 expect the diffuse
    normals to blur with subsurface scattering and the specular ones to stay sharp.
    """
    from ..capture.subsurface import SubsurfaceConfig, screen_space_diffusion

    mat = replace(sphere_material(roughness=0.35), normal=bump_normal_map())
    r = sy.render_view(dome, camera, 0.1, mat)
    mask = r["mask"] > 0.5
    depth = np.einsum("hwi,i->hw", r["position"] - camera.center.astype(np.float32), camera.R[2].astype(np.float32))
    mpp = float(np.median(depth[mask])) / float(camera.K[0, 0])
    base = SubsurfaceConfig()
    rows = []
    for k in mfp_scales:
        if k > 0:
            cfg = SubsurfaceConfig(sigma_s_per_mm=tuple(x / k for x in base.sigma_s_per_mm),
                                   sigma_a_per_mm=tuple(x / k for x in base.sigma_a_per_mm))
            D = np.stack([screen_space_diffusion(d, r["albedo"], mask, mpp, cfg) for d in r["diffuse"]])
        else:
            D = r["diffuse"]
        img = D + r["specular"]
        rr = {**r, "cross": img[:7], "parallel": img[7:]}
        e = sphere_errors(dome, camera, mat, replace(RecoveryConfig(), alpha_ref=0.35), rendered=rr)
        rows.append({"mfp_x_skin1": float(k), **e})
    return rows


def run_sweeps(cfg: SweepConfig, progress=None) -> dict[str, list[dict]]:
    """Run the enabled sweeps; returns name -> rows."""
    from ..stage.dome import load_dome

    dome = load_dome(cfg.dome)
    cam = dome.cameras_of("high_speed")[0].scaled(cfg.camera_scale)
    out = {}
    for name in cfg.enabled:
        if name == "roughness":
            out[name] = roughness_sweep(dome, cam, cfg.roughness)
        elif name == "dome_radius":
            out[name] = radius_sweep(cfg.dome, cfg.camera_scale, cfg.dome_radius)
        elif name == "motion":
            out[name] = motion_sweep(dome, cam, cfg.speeds, cfg.flow_methods)
        elif name == "subsurface":
            out[name] = subsurface_sweep(dome, cam, cfg.subsurface_mfp)
        elif name == "interreflection":  # on the capture's performer: diffcap.validation.validate runs it
            continue
        else:
            from ..core.errors import ConfigError

            raise ConfigError(f"sweeps.enabled: unknown sweep {name!r} (roughness, dome_radius, motion, subsurface, "
                              "interreflection)")
        if progress is not None:
            progress(1)
    return out
