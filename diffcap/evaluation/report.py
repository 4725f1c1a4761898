"""``report.md`` of an evaluation: every table of results.json, the figures, and where numbers come from."""
from __future__ import annotations

from pathlib import Path

from ..core.atomic import write_text


def _f(x, nd=4) -> str:
    if x is None:
        return "—"
    try:
        if x != x:  # NaN
            return "—"
    except TypeError:
        return str(x)
    return f"{x:.{nd}g}" if abs(x) < 1e4 else f"{x:.0f}"


def _table(header: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


def write_report(path: Path, res: dict, cfg) -> Path:
    """Write the report of one evaluation run (``res`` is results.json's content)."""
    L = [f"# Evaluation report — protocol `{cfg.name}`", ""]
    if res["small_data"]:
        L += ["**These are small-data numbers**: a small training set (few frames, small crops and maps) and a "
              "shortened schedule on CPU. They check that the pipeline works end to end; they are not comparable "
              "to the paper's numbers, which are printed beside them for reference only.", ""]
    L += [f"Performer (the truth): {res.get('performer', {}).get('description', cfg.data.performer)}.", ""]
    L += [f"Runtime of this run: {res['runtime_s']} s (resumed steps are not re-run)."
          + (f" {cfg.runtime_note}" if cfg.runtime_note else ""), "",
          f"Test segments: {', '.join(res['split']['test_segments'])} "
          f"({len(res['split']['test_frames'])} frames); no training step and no checkpoint selection saw them "
          "(one rule for every method: each asset run, ours and every ablation, is evaluated at its `best.pt`, "
          "selected on the validation segments; the baselines keep their weights with the best geometry RMSE on "
          "the same validation segments). Ground truth is read only here, for the comparisons.", "",
          f"{res['lpips']}.", ""]
    L += ["## Where the numbers come from", ""]
    L += _table(["method", "run folder"], [[k, f"`{v}`"] for k, v in res["sources"].items()])

    L += ["## Table 2: geometry RMSE on the held-out segments", "",
          "RMSE over mesh texels and x, y, z of the geometry map, mean over test frames and input views; "
          "normalised units are the asset's coordinates in [-1, 1] (the paper's units).", ""]
    L += _table(["method", "RMSE (normalised)", "RMSE (mm)", "paper (normalised)"],
                [[m, _f(v["geo_rmse"]), _f(v["geo_rmse_mm"]), "—" if v["paper"] is None else f"{v['paper']:.6f}"]
                 for m, v in res["table2"].items()])
    L += ["![Fig. 19](figures/fig19_geometry_rmse_per_frame.png)", "",
          "![Table 2](figures/table2_geometry_rmse.png)", "", "![geometry](figures/geometry_first_test_frame.png)", ""]

    L += ["## Map errors (full-resolution textures)", "",
          "Normal angle between tangent-space normals; albedo and specular relative L1 (sum |est - true| / sum |true|) "
          "over all texels of the full-resolution maps, mean over test frames and views.", ""]
    L += _table(["method", "geometry RMSE (mm)", "normal (deg)", "albedo rel.", "specular rel."],
                [[m, _f(v["geo_rmse_mm"]), _f(v["normal_deg"]), _f(v["albedo_rel"]), _f(v["specular_rel"])]
                 for m, v in res["maps"].items()])

    rl = res["relit"]
    L += ["## Relit comparisons", "",
          f"Held-out frames {rl['frames']} rendered by the asset renderer at {rl['size']}² px, {rl['spp']} spp, "
          "truth and prediction through the same code path (diffcap/asset/renderer.py). Metrics on the face mask "
          "of the truth; PSNR/SSIM/LDR-FLIP on the sRGB pair at the truth's exposure, HDR-FLIP on the linear pair. "
          "PSNR of identical images is capped at 100 dB. `truth_reseeded` is the truth rendered with other "
          "samples: what Monte Carlo noise alone costs when samples are not shared. Every method is rendered with "
          "the truth's own samples, so its differences to the truth are mostly the asset's.", ""]
    L += ["### Overall (mean over lightings, views and frames)", ""]
    L += _table(["method", "PSNR (dB)", "SSIM", "FLIP LDR", "FLIP HDR"],
                [[m, _f(v["psnr"]), _f(v["ssim"]), _f(v["flip_ldr"]), _f(v["flip_hdr"])] for m, v in rl["overall"].items()])
    L += ["### Per lighting (PSNR dB / SSIM / FLIP LDR)", ""]
    methods = list(rl["by_light"])
    L += _table(["lighting", *methods],
                [[Lg, *[f"{_f(rl['by_light'][m][Lg]['psnr'])} / {_f(rl['by_light'][m][Lg]['ssim'], 3)} / "
                        f"{_f(rl['by_light'][m][Lg]['flip_ldr'], 3)}" for m in methods]] for Lg in rl["lights"]])
    L += ["### Per view (PSNR dB / SSIM / FLIP LDR)", ""]
    views = list(next(iter(rl["by_view"].values())))
    L += _table(["view", *methods],
                [[v, *[f"{_f(rl['by_view'][m][v]['psnr'])} / {_f(rl['by_view'][m][v]['ssim'], 3)} / "
                       f"{_f(rl['by_view'][m][v]['flip_ldr'], 3)}" for m in methods]] for v in views])
    for Lg in rl["lights"]:
        for v in views:
            L += [f"![relit {Lg} {v}](figures/relit_{Lg}_{v}.png)"]
    grid = next(m for m in methods if m != "truth_reseeded")  # run._relight draws the first method's grid
    L += ["", f"![grid](figures/relit_grid_{grid}.png)", ""]

    ab = res["ablations"]
    L += ["## Ablations (Sec. 7.3)", "",
          "Each ablated asset is its own `diffcap train` run (same training set, seed and schedule as `ours`, "
          "run folders above); relit numbers are the overall means of the relit comparisons above.", ""]

    def relit_rows(names):
        ov = rl["overall"]
        return _table(["method", "relit PSNR (dB)", "relit SSIM", "relit FLIP LDR"],
                      [[m, _f(ov[m]["psnr"]), _f(ov[m]["ssim"], 3), _f(ov[m]["flip_ldr"], 3)] for m in names if m in ov])

    if "disentanglement" in ab:
        d = ab["disentanglement"]["geo_rmse_by_view"]
        L += ["### Without expression/view disentanglement", "",
              "Geometry RMSE (normalised) by input view; `novel:` views were never used in training "
              "(rendered here like the training set's crops, azimuth/elevation in the name). "
              "The run without disentanglement sets L_exp = L_view = L_cro = 0.", ""]
        L += _table(["input view", *d], [[v, *[_f(d[m][v]) for m in d]] for v in d["ours"]])
        L += ["Std over views: " + ", ".join(f"{m} {_f(s)}" for m, s in ab["disentanglement"]["std_over_views"].items()),
              ""] + relit_rows(["ours", "no_disentangle"])
        L += ["![views](figures/ablation_view_disentanglement.png)", ""]
    if "pose_augmentation" in ab:
        d = ab["pose_augmentation"]
        L += ["### Without the pose latent and augmentation", "",
              "Frame-to-frame jitter of rigid texels (the least-moving fraction in the truth) over the test sequence: "
              "RMS of predicted minus true displacement between consecutive frames, mm. The ablated run has no "
              "augmentation, L_geo = L_pos = 0 and a pose latent of size 1.", ""]
        L += _table(["method", "rigid jitter (mm)", "rigid texels", "frame pairs"],
                    [[m, _f(v["rigid_jitter_mm"]), str(v["rigid_texels"]), str(v["frame_pairs"])] for m, v in d.items()])
        L += relit_rows(["ours", "no_pose_aug"]) + ["![jitter](figures/ablation_pose_jitter.png)", ""]
    cols = ["variant", "albedo rel. (all)", "normal deg (all)", "specular rel. (all)", "albedo rel. (dynamic)",
            "normal deg (dynamic)"]
    row = lambda m, v: [m, *[_f(v[f]) for f in ("albedo_rel_full", "normal_deg_full", "specular_rel_full",  # noqa: E731
                                                  "albedo_rel_dynamic", "normal_deg_dynamic")]]
    d = ab["wrinkle_maps"]
    c = d["crop"]
    L += ["### Without wrinkle maps (direct texture prediction + upsampling)", "",
          "`ours`: wrinkle maps upsampled and added to the full-resolution neutral (Eq. 14); `no_wrinkle_maps`: an asset "
          "trained with `model.wrinkle_maps=false`, whose texture VAE predicts the whole stack (its base is the "
          "neutral's flat mean), upsampled as a whole at inference. Errors of the full-resolution maps "
          f"({c['map_size'][1]}x{c['map_size'][0]} texels, the performer's map size; view 0 input; mean over test frames) "
          "on all texels and on the dynamic texels (below).", ""]
    L += _table(cols, [row(m, v) for m, v in d.items() if m != "crop"])
    L += relit_rows(["ours", "no_wrinkle_maps"])
    L += [f"Crops: {c['size']}x{c['size']} full-resolution texels at ({c['x0']}, {c['y0']}), test frame {c['frame']} "
          "(the window where the truth departs most from the neutral).", "",
          "![albedo crops](figures/ablation_wrinkle_maps_crops_albedo.png)", "",
          "![normal crops](figures/ablation_wrinkle_maps_crops_normal.png)", ""]
    d = ab["static_textures"]
    L += ["### Static vs dynamic textures (Fig. 15)", "",
          "`ours` (dynamic textures) against `ours_static_tex`: the same geometry with the neutral's full-resolution "
          f"textures for every frame. Dynamic texels: per test frame the {d['dynamic_fraction']:.0%} of texels where "
          "the truth departs most from the neutral (wrinkles, blood flow); on the other texels the two differ little "
          "by construction.", ""]
    L += _table(cols, [row(m, v) for m, v in d.items() if m != "dynamic_fraction"])
    L += relit_rows(["ours", "ours_static_tex"]) + ["![per frame](figures/ablation_textures_per_frame.png)", ""]
    L += ["## Baseline selection", ""]
    L += _table(["baseline", "validation geometry RMSE (normalised)"],
                [[k, _f(v.get("val_geo_rmse"))] for k, v in res["baseline_selection"].items()])
    L += ["Every number above is in `results.json`."]
    return write_text(path, "\n".join(L) + "\n") or Path(path)
