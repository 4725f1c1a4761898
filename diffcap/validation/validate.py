"""``diffcap validate``: recovery error against the rendered truth, as metrics JSON and a report.

For each frame of a capture (diffcap/capture/dataset.py layout) and each high-speed camera:

- separation (captures written with ``components = true``): specular leakage of the
  cross-polarized full-on image (its pure-specular energy over the parallel image's), and the
  diffuse contamination of the specular estimate (``|S_est - S_true| / S_true`` and its signed
  bias), on skin pixels;
- normals: angular error (degrees; mean, median, 95th percentile) of the per-channel diffuse
  normals, the specular normals (where trusted) and the output normal vs the ground-truth
  shading normal, on skin pixels seen at n.v > ``min_cos``;
- albedo and specular intensity: relative error per channel (mean |rel|, median, p95, bias);
- view angle: the same errors binned by the angle between the true normal and the view;

and for the merged UV maps, the same errors against the performer's maps (tangent-space
normals compared in the mesh's frame). Sweeps on synthetic spheres (:mod:`sweeps`) explain
where the errors come from. Outputs: ``metrics.json``, ``report.md``, ``figures/*.png``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..capture.truth import TRUTH_GEOMETRY_NOTE, CaptureTruth
from ..core.atomic import write_text
from ..core.frames import frame_name
from ..recover import mapfiles
from . import figures as fg
from ..recover.photometric.normals import angle_deg
from ..recover.photometric.pipeline import PhotometricConfig
from ..recover.photometric.samples import RecoveryConfig
from .sweeps import SweepConfig, _stats, image_errors


@dataclass(frozen=True)
class ValidateConfig:
    """``[validate]`` table of an eval preset."""

    min_cos: float = 0.1
    """pixels whose true normal is seen more obliquely than acos(min_cos) are excluded"""
    min_albedo: float = 0.05
    """pixels with a true albedo below this (per channel) are excluded from relative albedo errors"""
    angle_bins_deg: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
    """bin edges of the view-angle breakdown"""
    sweeps: SweepConfig = field(default_factory=SweepConfig)
    """error-explaining sweeps on synthetic spheres"""


def _image_error_figure(path: Path, sheets, f: int) -> dict[str, float]:
    """Error maps of one frame, one row per camera; the scale per unit from the data (rounded-up p95).

    Returns the scales used, unit -> vmax.
    """
    units = {}
    for _, panels in sheets:
        for _, val, mask, unit in panels:
            units.setdefault(unit, []).append(np.asarray(val)[np.asarray(mask, bool)])
    vmax = {u: fg.data_scale(v) for u, v in units.items()}
    rows = [[fg.Panel(t, val, mask, u, vmax[u]) for t, val, mask, u in panels] for _, panels in sheets]
    fg.error_grid(path, rows, [name for name, _ in sheets],
                  f"Frame {f}: recovery error vs rendered truth (grey: not evaluated; scale = p95 of the data, rounded up)")
    return vmax


def separation_metrics(cap: CaptureTruth, f: int, cam, est: dict, skin: np.ndarray, cfg: PhotometricConfig) -> dict:
    """Leakage and contamination of one camera (empty dict if the capture has no components)."""
    rc = cfg.recovery
    try:
        _, s_cross = cap.components(f, cam, "full", rc.cross_group)
        _, s_par = cap.components(f, cam, "full", rc.parallel_group)
    except Exception:  # noqa: BLE001 - captures without components: report nothing
        return {}
    m = skin
    e_par = float(s_par[m].sum()) + 1e-30
    s_est = est["specular_full"][m] * rc.led_transmission
    return {"specular_leakage_cross": float(s_cross[m].sum()) / e_par,
            "diffuse_contamination": float(np.abs(s_est - s_par[m]).sum()) / e_par,
            "specular_bias": float((s_est - s_par[m]).sum()) / e_par}


def _channel_rel(rel: np.ndarray, mask: np.ndarray, truth: np.ndarray, min_albedo: float) -> dict:
    """Per-channel |relative error| statistics and bias where that channel's true albedo exceeds ``min_albedo``."""
    out = {}
    for i, c in enumerate("RGB"):
        mc = mask & (truth[..., i] > min_albedo)
        x = rel[..., i][mc]
        out[c] = {**_stats(np.abs(x)), "bias": float(x.mean()) if x.size else float("nan")}
    return out


def view_angle_rows(errs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], bins) -> list[dict]:
    """Pooled (angle deg, diffuse-normal error deg, albedo |rel|) triples -> per-bin statistics."""
    if not errs:
        return []
    ang = np.concatenate([e[0] for e in errs])
    dn = np.concatenate([e[1] for e in errs])
    ar = np.concatenate([e[2] for e in errs])
    rows = []
    for a, b in zip(bins[:-1], bins[1:]):
        s = (ang >= a) & (ang < b)
        rows.append({"view_angle_deg": [float(a), float(b)], "n": int(s.sum()),
                     "diffuse_normal_deg": _stats(dn[s])["mean"] if s.any() else float("nan"),
                     "albedo_rel": float(np.nanmean(ar[s])) if s.any() else float("nan")})
    return rows


def texel_mask(mesh, size: int, parts) -> np.ndarray:
    """bool (size, size): the texels of the mesh's UV layout on ``parts`` (where maps are compared)."""
    from ..recover.photometric.uvmerge import texel_layout

    lay = texel_layout(mesh, size, parts)
    m = np.zeros(size * size, bool)
    m[lay.index] = True
    return m.reshape(size, size)


def uv_metrics(maps: dict, truth, layout_mask: np.ndarray, cfg: ValidateConfig) -> tuple[dict, dict]:
    """Errors of merged maps vs truth PBRMaps resized to the maps' size; returns (metrics, error images)."""
    import cv2

    S = maps["albedo"].shape[0]

    def rs(a):
        return cv2.resize(np.ascontiguousarray(a, np.float32), (S, S), interpolation=cv2.INTER_AREA)

    t_alb, t_spec = rs(truth.albedo), rs(truth.specular)
    t_n = rs(truth.normal)
    t_n /= np.maximum(np.linalg.norm(t_n, axis=-1, keepdims=True), 1e-9)
    m = (maps["weight"] > 0) & layout_mask
    e_n = angle_deg(maps["normal_tangent"], t_n)
    ma = m & (t_alb[..., 1] > cfg.min_albedo)
    rel = maps["albedo"] / np.maximum(t_alb, 1e-6) - 1.0
    srel = maps["specular"] / np.maximum(t_spec, 1e-6) - 1.0
    out = {"coverage": float(m.sum() / max(layout_mask.sum(), 1)),
           "normal_tangent_deg": _stats(e_n[m]),
           "albedo_rel": _channel_rel(rel, m, t_alb, cfg.min_albedo),
           "specular_rel": {**_stats(np.abs(srel[m])), "bias": float(srel[m].mean()) if m.any() else float("nan")}}
    return out, {"normal_deg": np.where(m, e_n, 0), "albedo_rel": np.where(ma, np.abs(rel[..., 1]), 0), "mask": m}


def sweep_figures(sweeps: dict, fig_dir: Path) -> list[str]:
    """Plot each sweep; returns the figure file names."""
    names = []
    if "roughness" in sweeps:
        r = sweeps["roughness"]
        x = [row["alpha"] for row in r]
        fg.curve_panels(fig_dir / "sweep_roughness.png", x, [
            ("normal error, mean (deg)", {"specular normal": [row["specular_normal_deg"]["mean"] for row in r],
                                          "diffuse normal (G)": [row["diffuse_normal_g_deg"]["mean"] for row in r]}),
            ("specular intensity bias (%)", {"rho_s bias": [100 * row["specular_rel"]["bias"] for row in r]})],
            "GGX alpha of the sphere", "Roughness sweep (noise-free sphere; recovery's reference lobe at alpha "
            f"{RecoveryConfig().alpha_ref:g}): errors vs GGX alpha")
        names.append("sweep_roughness.png")
    if "dome_radius" in sweeps:
        r = sweeps["dome_radius"]
        nrm_, alb_ = {}, {}
        for nf in (True, False):
            rows = [row for row in r if row["near_field"] == nf]
            tag = "near-field correction" if nf else "distant-light model"
            nrm_[tag] = [row["diffuse_normal_g_deg"]["mean"] for row in rows]
            alb_[tag] = [100 * row["albedo_rel"]["G"]["mean"] for row in rows]
        fg.curve_panels(fig_dir / "sweep_dome_radius.png", sorted({row["radius_m"] for row in r}),
                        [("diffuse normal (G) error, mean (deg)", nrm_), ("albedo |rel| (G), mean (%)", alb_)],
                        "dome radius (m)", "Dome-radius sweep (noise-free sphere): near-field correction on/off")
        names.append("sweep_dome_radius.png")
    if "motion" in sweeps:
        r = sweeps["motion"]
        nrm_, alb_ = {}, {}
        for m in sorted({row["flow"] for row in r}):
            rows = [row for row in r if row["flow"] == m]
            nrm_[f"flow = {m}"] = [row["diffuse_normal_g_deg"]["mean"] for row in rows]
            alb_[f"flow = {m}"] = [100 * row["albedo_rel"]["G"]["mean"] for row in rows]
        fg.curve_panels(fig_dir / "sweep_motion.png", sorted({row["speed_m_s"] for row in r}),
                        [("diffuse normal (G) error, mean (deg)", nrm_), ("albedo |rel| (G), mean (%)", alb_)],
                        "head speed (m/s)", "Motion sweep: textured sphere moving during the 1/24 s interval")
        names.append("sweep_motion.png")
    if "subsurface" in sweeps:
        r = sweeps["subsurface"]
        fg.curves(fig_dir / "sweep_subsurface.png", [row["mfp_x_skin1"] for row in r],
                  {"diffuse normal (G) mean (deg)": [row["diffuse_normal_g_deg"]["mean"] for row in r],
                   "diffuse normal (R) mean (deg)": [row["diffuse_normal_r_deg"]["mean"] for row in r],
                   "specular normal mean (deg)": [row["specular_normal_deg"]["mean"] for row in r]},
                  "mean free path (x Jensen skin1; 0 = no subsurface scattering)", "normal error (deg)",
                  "Subsurface sweep: bumpy sphere, diffuse normals blur, specular normals stay sharp")
        names.append("sweep_subsurface.png")
    return names


def validate(capture_dir, recovered_dir, out, cfg: PhotometricConfig, vcfg: ValidateConfig, frames=None,
             run_sweeps: bool = True) -> dict:
    """Compute metrics and write ``metrics.json``, ``report.md`` and ``figures/``; returns the metrics."""
    from ..core.runfolder import progress

    cap = CaptureTruth(capture_dir)
    rec = Path(recovered_dir)
    out = Path(out)
    fig_dir = out / "figures"
    frames = list(frames) if frames is not None else cap.frames
    perf = cap.performer()
    metrics = {"capture": str(cap.root), "recovered": str(rec), "frames": {}, "layer": cfg.layer,
               "geometry": recovered_geometry(rec)}
    hist_n = {"output": [], "diffuse (G)": [], "specular (trusted)": []}
    va = []
    scales = {}  # figure kind -> {unit: colour-scale maximum} of the last frame (stated in the report)
    layout_mask = None
    bar = progress(total=len(frames), desc="validate", unit="frame")
    for f in frames:
        fm = {"cameras": {}}
        sheets = []  # (camera, [(title, value, mask, unit)])
        for cam in cap.hs:
            est = mapfiles.read_view(rec, f, cam.name)
            gt = cap.gt(f, cam)
            v = -cam.pixel_rays().astype(np.float32)
            cos = np.einsum("hwi,hwi->hw", gt["normal"], v)
            skin = (gt["part"] == 1) & (gt["alpha"] > 0.99) & (cos > vcfg.min_cos)
            e = image_errors(est, gt["normal"], skin, albedo=None, specular=gt["specular"])
            ma = skin & (gt["albedo"][..., 1] > vcfg.min_albedo) & (est["mask"] > 0)
            rel = est["albedo"] / np.maximum(gt["albedo"], 1e-6) - 1.0
            e["albedo_rel"] = _channel_rel(rel, skin & (est["mask"] > 0), gt["albedo"], vcfg.min_albedo)
            e["separation"] = separation_metrics(cap, f, cam, est, skin, cfg)
            e["skin_pixels"] = int(skin.sum())
            fm["cameras"][cam.name] = e
            dn = angle_deg(est["normal_diffuse_g"], gt["normal"])
            sn = angle_deg(est["normal_specular"], gt["normal"])
            ms = skin & (est["spec_conf"] > 0.5)
            on = angle_deg(est["normal"], gt["normal"])
            hist_n["output"].append(on[skin])
            hist_n["diffuse (G)"].append(dn[skin])
            hist_n["specular (trusted)"].append(sn[ms])
            va.append((np.degrees(np.arccos(np.clip(cos[ma], -1, 1))), dn[ma], np.abs(rel[..., 1][ma])))
            sheets.append((cam.name, [("output normal", on, skin, "deg"), ("diffuse normal (G)", dn, skin, "deg"),
                                      ("specular normal (trusted)", sn, ms, "deg"),
                                      ("albedo |rel| (G)", np.abs(rel[..., 1]), ma, "|rel|")]))
        scales["image"] = _image_error_figure(fig_dir / f"{frame_name(f)}_image_errors.png", sheets, f)
        # merged UV maps
        maps = mapfiles.read_maps(rec, f, require=mapfiles.UV_LAYERS)
        if layout_mask is None:
            layout_mask = texel_mask(perf.mesh_at(cap.frame_time(f)), maps["albedo"].shape[0], cfg.merge.parts)
        truth = cap.maps(f, perf)
        um, uimg = uv_metrics(maps, truth, layout_mask, vcfg)
        fm["merged"] = um
        scales["uv"] = _image_error_figure(fig_dir / f"{frame_name(f)}_uv_errors.png", [("merged UV", [
            ("tangent-space normal", uimg["normal_deg"], uimg["mask"], "deg"),
            ("albedo |rel| (G)", uimg["albedo_rel"], uimg["mask"], "|rel|")])], f)
        metrics["frames"][str(f)] = fm
        bar.update(1)
    bar.close()
    metrics["view_angle"] = view_angle_rows(va, vcfg.angle_bins_deg)
    fg.hist_overflow(fig_dir / "hist_normals.png", {k: np.concatenate(v) if v else np.zeros(0) for k, v in hist_n.items()},
                     "angular error vs true shading normal (deg)", 15.0,
                     f"Normal errors on skin, all frames and high-speed cameras (layer {cfg.layer})")
    figs = ["hist_normals.png"]
    if run_sweeps and vcfg.sweeps.enabled:
        from ..core import mitsuba_env
        from .sweeps import run_sweeps as _run

        mitsuba_env.init("rgb")
        metrics["sweeps"] = _run(vcfg.sweeps)
        figs += sweep_figures(metrics["sweeps"], fig_dir)
    if run_sweeps and "interreflection" in vcfg.sweeps.enabled:
        from .effects import capture_interreflection

        rows = capture_interreflection(cap, perf, frames[0], cfg.recovery, vcfg.sweeps)
        if rows:
            metrics["interreflection"] = rows
            fg.bars(fig_dir / "interreflection.png", [r["region"] for r in rows],
                    {"direct light only": [r["error_direct"] for r in rows],
                     f"with inter-reflection (max_depth {rows[0]['depth']})": [r["error_deep"] for r in rows],
                     "change between the two": [r["change"] for r in rows]},
                    "output-normal error or change, mean (deg)",
                    f"Inter-reflection: recovered normals per facial region ({rows[0]['camera']}, frame {rows[0]['frame']}, "
                    "noise-free)")
            figs.append("interreflection.png")
    write_text(out / "metrics.json", json.dumps(metrics, indent=1, default=_json_default))
    metrics["figure_scales"] = scales
    write_text(out / "report.md", report_markdown(metrics, frames, [c.name for c in cap.hs], figs))
    return metrics


def recovered_geometry(rec) -> str:
    """The geometry a ``recover photometric`` run used (its manifest's ``geometry``)."""
    try:
        return json.loads((Path(rec) / "manifest.json").read_text()).get("geometry", "")
    except (OSError, ValueError):
        return ""


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _f(x, nd=2):
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def effects_markdown(metrics: dict) -> list[str]:
    """The report's section on the effects the fast renderer leaves out (subsurface sweep, inter-reflection)."""
    sss = metrics.get("sweeps", {}).get("subsurface", [])
    ir = metrics.get("interreflection", [])
    if not sss and not ir:
        return []
    L = ["## Effects the fast renderer leaves out", ""]
    if sss:
        L += ["Subsurface scattering (bumpy sphere, fast renderer's screen-space diffusion; mean free path as a multiple "
              "of skin1's, 0 = none). Ma et al. 2007: the diffuse normals blur, the specular normals stay sharp.", "",
              "| mean free path | diffuse n (G) deg | diffuse n (R) deg | specular n deg |", "|---|---|---|---|"]
        for r in sss:
            L.append(f"| {r['mfp_x_skin1']:g} x | {_f(r['diffuse_normal_g_deg']['mean'])} | "
                     f"{_f(r['diffuse_normal_r_deg']['mean'])} | {_f(r['specular_normal_deg']['mean'])} |")
        d0, d1, s0, s1 = (sss[0]["diffuse_normal_g_deg"]["mean"], sss[-1]["diffuse_normal_g_deg"]["mean"],
                          sss[0]["specular_normal_deg"]["mean"], sss[-1]["specular_normal_deg"]["mean"])
        L += ["", f"Diffuse (G) {_f(d0)} -> {_f(d1)} deg, specular {_f(s0)} -> {_f(s1)} deg from the first to the last row: "
              + ("the claim holds here." if (d1 - d0) > 2 * abs(s1 - s0) else "the claim does not hold here."), ""]
    if ir:
        r0 = ir[0]
        L += [f"Inter-reflection (reference renderer, stokes + volpath, max_depth {r0['depth']} against 2 at the same seed, "
              f"{r0['spp']} spp, added to the fast renderer's noise-free images; camera {r0['camera']}, frame {r0['frame']}, "
              "one ray per pixel centre; output normal recovered with the preset's settings; one seed, so the "
              "per-region values carry the reference's Monte Carlo noise: raise `interreflection_spp` to reduce it):", "",
              "| region | pixels | extra light (cross full) | n error, direct only (deg) | with inter-reflection (deg) | "
              "mean change (deg) |", "|---|---|---|---|---|---|"]
        for r in ir:
            L.append(f"| {r['region']} | {r['pixels']} | {100 * r['extra']:.2f} % | {_f(r['error_direct'])} | "
                     f"{_f(r['error_deep'])} | {_f(r['change'])} |")
        L.append("")
    return L


def report_markdown(metrics: dict, frames, cams, figs) -> str:
    """The human-readable report: tables per frame/camera, merged, view angle, sweeps, causes."""
    geo = metrics.get("geometry", "")
    L = ([f"**{TRUTH_GEOMETRY_NOTE}**", ""] if geo == TRUTH_GEOMETRY_NOTE else []) + [
         "# Photometric recovery vs rendered truth", "",
         f"Capture `{metrics['capture']}`, recovered `{metrics['recovered']}`, subframe layer `{metrics['layer']}`, "
         f"geometry: {geo or 'unknown'}.", ""]
    for f in frames:
        fm = metrics["frames"][str(f)]
        L += [f"## Frame {f}", "", "| camera | diffuse n (G) mean/med/p95 deg | output n mean/med/p95 deg | "
              "specular n mean/med/p95 (trusted %) | "
              "albedo |rel| R/G/B | specular |rel| (bias) | spec leakage | diffuse contamination (bias) |",
              "|---|---|---|---|---|---|---|---|"]
        for c in cams:
            e = fm["cameras"][c]
            d, s, o = e["diffuse_normal_g_deg"], e["specular_normal_deg"], e["normal_deg"]
            a = e["albedo_rel"]
            sep = e.get("separation") or {}
            L.append(f"| {c} | {_f(d['mean'])}/{_f(d['median'])}/{_f(d['p95'])} | {_f(o['mean'])}/{_f(o['median'])}/{_f(o['p95'])} "
                     f"| {_f(s['mean'])}/{_f(s['median'])}/{_f(s['p95'])} "
                     f"({100 * e['specular_trusted_fraction']:.0f}%) | {_f(a['R']['mean'], 3)}/{_f(a['G']['mean'], 3)}/{_f(a['B']['mean'], 3)} | "
                     f"{_f(e['specular_rel']['mean'], 3)} ({_f(e['specular_rel']['bias'], 3)}) | {_f(sep.get('specular_leakage_cross'), 4)} | "
                     f"{_f(sep.get('diffuse_contamination'), 3)} ({_f(sep.get('specular_bias'), 3)}) |")
        m = fm["merged"]
        L += ["", f"Merged UV maps: coverage {100 * m['coverage']:.1f}% of the skin texels; tangent normal error "
              f"mean {_f(m['normal_tangent_deg']['mean'])} / median {_f(m['normal_tangent_deg']['median'])} / p95 "
              f"{_f(m['normal_tangent_deg']['p95'])} deg; albedo |rel| R/G/B {_f(m['albedo_rel']['R']['mean'], 3)}/"
              f"{_f(m['albedo_rel']['G']['mean'], 3)}/{_f(m['albedo_rel']['B']['mean'], 3)}; specular |rel| "
              f"{_f(m['specular_rel']['mean'], 3)} (bias {_f(m['specular_rel']['bias'], 3)}).", "",
              f"![image errors](figures/{frame_name(f)}_image_errors.png)", "",
              "Per camera (rows): output-normal error, diffuse-normal (G) error, specular-normal error (where trusted), "
              "albedo |rel|; "
              "colour scales are the rounded-up 95th percentiles, written on each colour bar.", "",
              f"![uv errors](figures/{frame_name(f)}_uv_errors.png)", "", "UV: tangent-normal error, albedo |rel| (scales on the colour bars).", ""]
    if metrics.get("view_angle"):
        L += ["## Error vs view angle (all cameras)", "", "| angle (deg) | pixels | diffuse n mean (deg) | albedo |rel| |", "|---|---|---|---|"]
        for r in metrics["view_angle"]:
            L.append(f"| {r['view_angle_deg'][0]:.0f}-{r['view_angle_deg'][1]:.0f} | {r['n']} | {_f(r['diffuse_normal_deg'])} | {_f(r['albedo_rel'], 3)} |")
        L.append("")
    for fig in figs:
        L += [f"![{fig}](figures/{fig})", ""]
    sw = metrics.get("sweeps", {})
    if sw:
        L += ["## Sweeps (synthetic spheres, noise-free)", ""]
        for name, rows in sw.items():
            L += [f"### {name}", "", "| setting | diffuse n mean (deg) | specular n mean (deg) | albedo |rel| G | specular bias |", "|---|---|---|---|---|"]
            for r in rows:
                key = ", ".join(f"{k}={r[k]}" for k in ("alpha", "radius_m", "near_field", "speed_m_s", "flow", "mfp_x_skin1")
                                if k in r)
                L.append(f"| {key} | {_f(r['diffuse_normal_g_deg']['mean'])} | {_f(r['specular_normal_deg']['mean'])} | "
                         f"{_f(r['albedo_rel']['G']['mean'], 4)} | {_f(r['specular_rel']['bias'], 3)} |")
            L.append("")
    L += effects_markdown(metrics)
    L += ["## What causes the residuals", "",
          "- **Diffuse normals / albedo**: the dome is tabulated exactly (LED positions, disk emission, polarized Fresnel "
          "transmission in, analyzer-dependent Fresnel exit), to first order in p/R (near field); with `shadowing` the LEDs "
          "the face hides from a point (shadow rays against the geometry) are taken out. What remains on a head: pixel "
          "footprints that span strongly curved geometry, creases or two parts (the truth is a box average of normals, the "
          "estimate the normal of averaged radiances; at low resolution most of the error, docs/RECOVERY_ACCURACY.md), "
          "light that arrives after more than one bounce (inter-reflection, above), shadows that move during the interval "
          "(traced on the reference-time geometry), motion during the 1/24 s interval (normals turn; flow aligns positions "
          "only), normal-map detail tilted far from the interpolated normal (the renderer's normal-map horizon check and "
          "terminator term are not modelled), and grazing views (T_out -> 0). Shot noise: the pattern fit "
          "(`pattern_fit`) weights each group's seven images by their variance.",
          "- **Specular normals** (`specular_model = dome`): the measured gradient direction is inverted against the "
          "dome's LED-by-LED response to the reference lobe (rim cut, discrete units, Fresnel, shadowing, the lat/lon "
          "polarizers through the analyzer). Where the lobe falls mostly outside the dome or between its units the "
          "response barely moves with the normal (small det dh/dn) and such pixels are not trusted. What remains: the "
          "reference lobe's roughness against the true one (roughness sweep), occluded LEDs when `shadowing` is off, normal-map "
          "detail within a pixel. With the closed forms (`uniform`) a rough lobe's centroid lags the mirror direction.",
          "- **Specular intensity**: measured over predicted full-pattern specular at the output normal; bias follows the "
          "true roughness against `alpha_ref` (roughness sweep) and, with `shadowing` off, occlusion.",
          "- **Subsurface scattering** (subsurface sweep; captures with `[subsurface] enabled`): the diffuse light spreads "
          "under the skin, so diffuse normals blur (red most), while specular normals, from light reflected at the "
          "surface, stay sharp (Ma et al. 2007).",
          "- **Merged maps**: views blend with view-angle and edge-distance weights; residual seams come from the views' "
          "different errors at grazing angles and from geometry errors when recovered geometry is used.", ""]
    return "\n".join(L)
