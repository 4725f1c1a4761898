"""``diffcap eval PROTOCOL --out DIR``: one protocol end to end, resumable.

Steps, each in its own folder under OUT (a finished step is reused on a rerun; a training that was
killed resumes from its ``last.pt``):

1. ``dataset/``: the training set, built from the performer's truth (or the protocol's given set).
2. ``train/ours``, ``train/no_disentangle``, ``train/no_pose_aug``: ``diffcap train`` runs of the
   asset (or a given checkpoint). The evaluation uses each run's ``best.pt``: the checkpoint
   selected on the *validation* segments (``diffcap.asset.train``), the rule the baselines follow
   too; no training step and no selection saw the test segments.
3. ``baselines/laine``, ``baselines/lombardi``: the re-implemented baselines, selected on the
   validation frames (:func:`diffcap.evaluation.baselines.split_indices`).
4. Measurements on the test segments (truth read here, for comparison only): Table 2 and the
   per-frame curve (Fig. 19), map errors, ablations, relit comparisons; ``results.json`` holds
   every number with the run folder it comes from, ``report.md`` the tables, ``figures/`` the figures.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..core import mitsuba_env
from ..core.atomic import write_text
from ..core.config import to_dict
from ..core.errors import ConfigError, InputError
from ..core.runfolder import RunFolder, config_mismatch, progress, run_difference
from . import figures as fig
from . import metrics as M
from .protocol import ProtocolConfig

PAPER_TABLE2 = {"laine": 0.015061, "lombardi": 0.012564, "ours": 0.010205}
"""Geometry RMSE of the paper's Table 2 (normalised units), printed for reference."""

GEOMETRY_METHODS = ("ours", "no_wrinkle_maps", "no_disentangle", "no_pose_aug", "laine", "lombardi", "mean_shape")


def _complete(folder: Path) -> bool:
    p = folder / "manifest.json"
    return p.is_file() and json.loads(p.read_text()).get("status") == "complete"


def _same_config(folder: Path, config, seed: int | None = None) -> None:
    """A step's folder (finished or not) is reused only for the config (and, where given, the seed)
    this protocol gives it; the refusal names what differs."""
    what = run_difference(folder, config) if seed is None else run_difference(folder, config, seed)
    if what:
        raise ConfigError(f"{folder}: holds a run with {what}, which this protocol would not make; use a new --out "
                          "(--force redoes every step of the protocol)")


def _performer(cfg: ProtocolConfig, out: Path):
    """The truth: the ICT performer in OUT/performer (made here once, reused on a rerun), the toy
    performer, or a given performer run folder."""
    d = cfg.data
    if d.performer == "toy":
        from ..dataset.toy import ToyPerformer

        return ToyPerformer(n_frames=d.frames or 40, segment_length=d.segment_length, seed=d.performer_seed)
    from ..dataset.from_truth import open_performer

    if d.performer != "ict":
        return open_performer(d.performer)
    root = out / "performer"
    if not _complete(root):
        from ..performer.config import load_performer_config
        from ..performer.synth import synth_performer

        pc = load_performer_config(d.performer_preset, d.performer_overrides, d.frames,
                                   where=f"eval data.performer_preset={d.performer_preset}")
        synth_performer(pc, root, d.performer_seed, preset_name=d.performer_preset)
    return open_performer(str(root))


def _performer_info(run, cfg: ProtocolConfig) -> dict:
    """What the truth is, for the report: face model kind, frames, seed, map size."""
    info = getattr(run, "info", None)
    if not isinstance(info, dict) or "model" not in info:
        return {"kind": "toy", "frames": int(run.n_frames),
                "description": f"the toy height-field performer, {int(run.n_frames)} frames, seed {cfg.data.performer_seed}"}
    kind = info["model"].get("kind", "?")
    d = {"kind": kind, "frames": int(info["n_frames"]), "seed": int(info.get("seed", -1)),
         "texture_size": int(info.get("texture_size", 0))}
    d["description"] = (f"{'the ICT Face Model' if kind == 'ict' else kind + ' face model'} performer "
                        f"`{getattr(run, 'root', '')}`, {d['frames']} frames, seed {d['seed']}, "
                        f"{d['texture_size']}² ground-truth maps")
    return d


def _dataset(cfg: ProtocolConfig, run, out: Path) -> Path:
    if cfg.data.training_set:
        return Path(cfg.data.training_set)
    root = out / "dataset"
    if not (root / "index.json").is_file():
        from ..dataset.from_truth import BuildConfig, build_from_truth

        bc = BuildConfig(spp=cfg.data.spp, segment_length=cfg.data.segment_length, max_frames=cfg.data.frames,
                         chunk_segments=cfg.data.chunk_segments)
        build_from_truth(run, root, bc, seed=cfg.seed)
    return root


def _train_assets(cfg: ProtocolConfig, data_dir: Path, out: Path) -> dict[str, Path]:
    from ..asset.train import load_config, train

    runs = {"ours": []}
    if cfg.ablation.wrinkle:
        runs["no_wrinkle_maps"] = list(cfg.ablation.no_wrinkle_overrides)
    if cfg.ablation.disentangle:
        runs["no_disentangle"] = list(cfg.ablation.no_disentangle_overrides)
    if cfg.ablation.pose:
        runs["no_pose_aug"] = list(cfg.ablation.no_pose_aug_overrides)
    paths = {}
    for name, extra in runs.items():
        if name == "ours" and cfg.asset.checkpoint:
            paths[name] = Path(cfg.asset.checkpoint)
            continue
        d = out / "train" / name
        tc = load_config(cfg.asset.preset, [*cfg.asset.overrides, *extra, f"seed={cfg.seed}"])
        _same_config(d, tc)
        if not (_complete(d) and (d / "last.pt").is_file()):
            train(tc, data_dir, d, resume=(d / "last.pt").is_file())
        if not (d / "best.pt").is_file():
            raise InputError(f"{d}: the training run has no best.pt (validation-selected checkpoint)")
        paths[name] = d / "best.pt"
    return paths


def _baselines(cfg: ProtocolConfig, data, out: Path):
    from .baselines import load_baseline, save_baseline, train_dam, train_laine

    nets, meta = {}, {}
    sizes = {"image": data.images.shape[-1], "geometry": data.geometry.shape[-1], "texture": data.textures.shape[-1]}
    for name, c, fn in (("laine", cfg.laine, train_laine), ("lombardi", cfg.lombardi, train_dam)):
        d = out / "baselines" / name
        ck = d / "model.pt"
        _same_config(d, c, cfg.seed)
        if not (_complete(d) and ck.is_file()):
            rf = RunFolder(d, f"evaluation.baseline.{name}", c, cfg.seed)
            net, m = fn(data, c, cfg.seed, d / "curve.csv")
            save_baseline(ck, name, net, c, sizes | {"pca": m.get("pca_components", 0)}, m)
            rf.finish()
        nets[name], meta[name] = load_baseline(ck, data)
    return nets, meta


def _even(idx: list[int], n: int) -> list[int]:
    if n >= len(idx):
        return list(idx)
    return [idx[int(round(i))] for i in np.linspace(0, len(idx) - 1, n)]


def _mean(x) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


# ---------------------------------------------------------------------------------------------
def run_protocol(cfg: ProtocolConfig, out: str | Path) -> dict:
    """Run (or resume) a protocol into ``out``; returns the results dict written to results.json."""
    from ..asset.data import AssetData, GeometryNorm
    from ..asset.infer import load_checkpoint
    from ..dataset.layout import TrainingSet
    from .predict import Predictor

    out = Path(out)
    what = config_mismatch(out, cfg)
    if what:
        raise ConfigError(f"{out} holds a protocol run with {what}; use a new --out")
    t0 = time.perf_counter()
    rf = RunFolder(out, "evaluation", cfg, cfg.seed, resumable=True)
    mitsuba_env.init("rgb")
    run = _performer(cfg, out)
    data_dir = _dataset(cfg, run, out)
    ts = TrainingSet.open(data_dir)
    ck_paths = _train_assets(cfg, data_dir, out)
    assets, cks = {}, {}
    for name, p in ck_paths.items():
        assets[name], cks[name] = load_checkpoint(p)
    ck = cks["ours"]
    mc = assets["ours"].cfg
    norm = GeometryNorm(tuple(ck["norm"]["centre"]), float(ck["norm"]["scale"]))
    data = AssetData(ts, mc.image_size, mc.geometry_size, mc.texture_size, norm=norm, image_scale=float(ck["image_scale"]))
    if not data.test_idx:
        raise InputError(f"training set {data_dir}: no test segments to evaluate on")
    nets, base_meta = _baselines(cfg, data, out)
    pred = Predictor(data, assets, laine=nets["laine"], dam=nets["lombardi"])
    figs = out / "figures"
    sources = {**{k: str(p.parent if p.name.endswith(".pt") else p) for k, p in ck_paths.items()},
               "laine": str(out / "baselines" / "laine"), "lombardi": str(out / "baselines" / "lombardi"),
               "mean_shape": str(data_dir), "dataset": str(data_dir)}
    sources |= {"ours_static_tex": sources["ours"], "performer": str(getattr(run, "root", cfg.data.performer))}
    res = {"protocol": to_dict(cfg), "small_data": cfg.small_data, "sources": sources,
           "performer": _performer_info(run, cfg),
           "lpips": M.LPIPS_SKIPPED, "paper_table2": PAPER_TABLE2, "baseline_selection": base_meta,
           "split": {"train_frames": [data.frame_ids[k] for k in data.train_idx],
                     "test_frames": [data.frame_ids[k] for k in data.test_idx],
                     "test_segments": sorted({data.segments[k] for k in data.test_idx})}}
    methods = pred.methods()
    res["table2"], res["fig19"] = _table2(pred, data, methods, figs)
    res["maps"] = _map_errors(pred, data, run, methods)
    res["ablations"] = _ablations(cfg, pred, data, run, ts, figs)
    res["relit"] = _relight(cfg, pred, data, run, ts, figs, [m for m in cfg.relight.methods if m in methods])
    res["runtime_s"] = round(time.perf_counter() - t0, 1)
    write_text(out / "results.json", json.dumps(res, indent=1, sort_keys=True, default=float))
    from .report import write_report

    write_report(out / "report.md", res, cfg)
    rf.finish(exclude=("manifest.json",))
    return res


# ---------------------------------------------------------------------------------------------
def frame_rmse(pred, data, method: str, frames) -> list[float]:
    """Table 2's per-frame geometry RMSE of ``method`` from single crops: for each frame index, the
    mean over the input views of the masked RMSE (normalised units)."""
    rows = []
    for k in frames:
        G, Mk = data.geometry[k].permute(1, 2, 0).numpy(), data.geometry_mask[k, 0].numpy()
        rows.append(_mean([M.geometry_rmse(pred.predict(method, k, v).geometry, G, Mk) for v in range(len(data.views))]))
    return rows


def _table2(pred, data, methods, figs: Path):
    """Geometry RMSE per method (mean over test frames and input views) and per frame."""
    scale = data.norm.scale
    per_frame = {m: frame_rmse(pred, data, m, data.test_idx) for m in GEOMETRY_METHODS if m in methods}
    table = {m: {"geo_rmse": _mean(r), "geo_rmse_mm": _mean(r) * scale * 1000.0, "paper": PAPER_TABLE2.get(m)}
             for m, r in per_frame.items()}
    fids = [data.frame_ids[k] for k in data.test_idx]
    fig.curves(figs / "fig19_geometry_rmse_per_frame.png", "Fig. 19: geometry RMSE per held-out frame",
               fids, per_frame, "frame id (test segments)", "geometry RMSE (normalised units, [-1, 1])",
               refs={f"paper {k}": v for k, v in PAPER_TABLE2.items()}, frames=True)
    fig.bars(figs / "table2_geometry_rmse.png", "Table 2: geometry RMSE (test segments)", list(table),
             {"measured": [table[m]["geo_rmse"] for m in table]}, "geometry RMSE (normalised units, [-1, 1])")
    k = data.test_idx[0]
    G = data.norm.inverse(data.geometry[k].permute(1, 2, 0).numpy()) * 1000.0
    fig.geometry_panel(figs / "geometry_first_test_frame.png",
                       f"Geometry of test frame {data.frame_ids[k]} (view {data.views[0]} input)", G,
                       {m: data.norm.inverse(pred.predict(m, k, 0).geometry) * 1000.0 for m in per_frame},
                       data.geometry_mask[k, 0].numpy())
    return table, {"frame_ids": fids, "geo_rmse": per_frame}


def _truth_stack(run, ts, fid: int) -> np.ndarray:
    """Full-resolution truth stack (H, W, 7): the performer's maps (the training set's when it has none)."""
    from ..dataset.layout import texture_stack

    if run is not None and hasattr(run, "maps"):
        m = run.maps(fid)
        return texture_stack(m.albedo, m.normal, m.specular)
    return ts.textures(fid)


def _resize_to(a: np.ndarray, shape) -> np.ndarray:
    import cv2

    if a.shape[:2] == tuple(shape[:2]):
        return a
    return cv2.resize(a, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def _map_errors(pred, data, run, methods) -> dict:
    """Full-resolution texture errors (and geometry) per method, mean over test frames and views."""
    out = {}
    for m in methods:
        acc = []
        for k in data.test_idx:
            T = _truth_stack(run, data.ts, data.frame_ids[k])
            G, Mk = data.geometry[k].permute(1, 2, 0).numpy(), data.geometry_mask[k, 0].numpy()
            for v in range(len(data.views)):
                p = pred.predict(m, k, v)
                acc.append(M.map_errors(p.geometry, G, Mk, data.norm.scale, _resize_to(p.full, T.shape), T))
        out[m] = {f: _mean([getattr(a, f) for a in acc]) for f in ("geo_rmse", "geo_rmse_mm", "normal_deg",
                                                                     "albedo_rel", "specular_rel")}
    return out


# ---------------------------------------------------------------------------------------------
def _ablations(cfg, pred, data, run, ts, figs: Path) -> dict:
    ab = {}
    methods = pred.methods()
    if "no_disentangle" in methods:
        ab["disentanglement"] = _view_ablation(cfg, pred, data, run, ts, figs)
    if "no_pose_aug" in methods:
        ab["pose_augmentation"] = _jitter_ablation(cfg, pred, data, figs)
    ab["wrinkle_maps"], ab["static_textures"] = _texture_ablations(cfg, pred, data, run, figs)
    return ab


def _novel_crops(cfg, data, run, ts, k: int):
    """Crops of test frame k from the protocol's novel views, rendered as the training set's crops."""
    from ..asset.renderer import orbit_centre
    from ..dataset import crops as C
    from ..dataset.from_truth import BuildConfig, default_landmarks
    from ..dataset.layout import CROP_SIZE

    bc = BuildConfig()
    fid = data.frame_ids[k]
    mesh = run.mesh(fid)
    lm = run.landmark_ids() if hasattr(run, "landmark_ids") else default_landmarks(run.neutral_mesh())
    cams = {f"az{az:+.0f}_el{el:+.0f}": C.aligned_crop_camera(orbit_centre((0, 0, 0), bc.distance, az, el),
                                                              mesh.positions[lm], bc.crop_extent, CROP_SIZE)
            for az, el in cfg.ablation.novel_views}
    P, Fc, UV, N, _ = mesh.render_arrays()
    rgb, masks = C.render_crops(P, Fc, UV, run.maps(fid).albedo, cams, ts.lights() or C.DEFAULT_LIGHTS,
                                spp=cfg.data.spp, seed=cfg.seed + 7000 + fid, normals=N)
    R, t = data.poses[k]
    dirs = {n: (R.T @ (c.center - t)) / np.linalg.norm(R.T @ (c.center - t)) for n, c in cams.items()}
    return rgb, masks, dirs


def _view_ablation(cfg, pred, data, run, ts, figs: Path) -> dict:
    """Geometry RMSE vs input view (training views and views no training step saw)."""
    from .predict import crop_tensor

    S = data.images.shape[-1]
    per = {m: {} for m in ("ours", "no_disentangle")}
    for k in progress(data.test_idx, desc="eval: novel views"):
        G, Mk = data.geometry[k].permute(1, 2, 0).numpy(), data.geometry_mask[k, 0].numpy()
        for m in per:
            for v, name in enumerate(data.views):
                per[m].setdefault(f"train:{name}", []).append(M.geometry_rmse(pred.predict(m, k, v).geometry, G, Mk))
        if run is not None and hasattr(run, "mesh"):
            rgb, masks, dirs = _novel_crops(cfg, data, run, ts, k)
            for name in rgb:
                img = crop_tensor(rgb[name], masks[name], S, data.image_scale)
                for m in per:
                    g = pred.predict(m, k, 0, image=img, view_dir=dirs[name]).geometry
                    per[m].setdefault(f"novel:{name}", []).append(M.geometry_rmse(g, G, Mk))
    table = {m: {v: _mean(x) for v, x in d.items()} for m, d in per.items()}
    views = list(table["ours"])
    fig.bars(figs / "ablation_view_disentanglement.png", "Geometry RMSE vs input view (with / without disentanglement)",
             views, {m: [table[m][v] for v in views] for m in table}, "geometry RMSE (normalised units, [-1, 1])")
    spread = {m: float(np.std([table[m][v] for v in views])) for m in table}
    return {"geo_rmse_by_view": table, "std_over_views": spread}


def _jitter_ablation(cfg, pred, data, figs: Path) -> dict:
    """Frame-to-frame jitter of rigid texels (those that move least in the truth), in mm."""
    geo = data.geometry.permute(0, 2, 3, 1).numpy()
    mask = data.geometry_mask[:, 0].numpy().min(0) > 0.5
    std = np.linalg.norm(geo.std(0), axis=-1)
    thr = np.quantile(std[mask], cfg.ablation.rigid_fraction)
    rigid = mask & (std <= thr)
    scale_mm = data.norm.scale * 1000.0
    out, curves = {}, {}
    pairs = [(a, b) for a, b in zip(data.test_idx[:-1], data.test_idx[1:])
             if data.frame_ids[b] == data.frame_ids[a] + 1]  # consecutive frames of the performance
    for m in ("ours", "no_pose_aug"):
        P = {k: [pred.predict(m, k, v).geometry for v in range(len(data.views))] for k in data.test_idx}
        j = []
        for a, b in pairs:
            for v in range(len(data.views)):
                d = (P[b][v] - P[a][v])[rigid] - (geo[b] - geo[a])[rigid]
                j.append(float(np.sqrt((d ** 2).sum(-1).mean())) * scale_mm)
        out[m] = {"rigid_jitter_mm": _mean(j), "rigid_texels": int(rigid.sum()), "frame_pairs": len(pairs)}
        curves[m] = [float(np.sqrt(((P[k][0] - geo[k])[rigid] ** 2).sum(-1).mean())) * scale_mm for k in data.test_idx]
    fig.curves(figs / "ablation_pose_jitter.png", "Rigid-texel position error over the test frames (view 0 input)",
               [data.frame_ids[k] for k in data.test_idx], curves, "frame id", "rigid-texel error (mm)", frames=True)
    return out


def _busiest_crop(score: np.ndarray, c: int) -> tuple[int, int]:
    """Top-left corner of the c x c window (on a half-window grid) where ``score`` (H, W) sums highest."""
    best, at = -1.0, (0, 0)
    for y in range(0, score.shape[0] - c + 1, max(1, c // 2)):
        for x in range(0, score.shape[1] - c + 1, max(1, c // 2)):
            v = float(score[y:y + c, x:x + c].sum())
            if v > best:
                best, at = v, (y, x)
    return at


TEXTURE_VARIANTS = ("ours", "no_wrinkle_maps", "ours_static_tex")


def _texture_ablations(cfg, pred, data, run, figs: Path) -> tuple[dict, dict]:
    """Full-resolution maps (the performer's map size) of ours (wrinkle maps upsampled + full neutral), the
    asset trained without wrinkle maps (its direct prediction upsampled) and static neutral textures, view 0
    input, every test frame: on all texels and on the frame's dynamic texels (the ``dynamic_fraction`` of
    texels where the truth departs most from the neutral). Returns (wrinkle-map ablation, static vs dynamic)."""
    variants = [m for m in TEXTURE_VARIANTS if m in pred.methods()]
    neutral = data.neutral_full.permute(1, 2, 0).numpy()
    per = {m: [] for m in variants}
    best = (-1.0, None)
    for k in data.test_idx:
        T = _truth_stack(run, data.ts, data.frame_ids[k])
        dev = np.abs(T - _resize_to(neutral, T.shape)).sum(-1)
        dyn = dev >= np.quantile(dev, 1.0 - cfg.ablation.dynamic_fraction)
        if float(dev.sum()) > best[0]:
            best = (float(dev.sum()), (k, T, dev))
        for m in variants:
            P = _resize_to(pred.predict(m, k, 0).full, T.shape)
            per[m].append({"albedo_rel_full": M.relative_l1(P[..., :3], T[..., :3]),
                           "normal_deg_full": M.normal_angle_deg(P[..., 3:6], T[..., 3:6]),
                           "specular_rel_full": M.relative_l1(P[..., 6], T[..., 6]),
                           "albedo_rel_dynamic": M.relative_l1(P[dyn][:, :3], T[dyn][:, :3]),
                           "normal_deg_dynamic": M.normal_angle_deg(P[..., 3:6], T[..., 3:6], dyn)})
    table = {m: {f: _mean([r[f] for r in rows]) for f in rows[0]} for m, rows in per.items()}
    fids = [data.frame_ids[k] for k in data.test_idx]
    fig.curves(figs / "ablation_textures_per_frame.png", "Dynamic-texel albedo error per held-out frame (view 0 input)",
               fids, {m: [r["albedo_rel_dynamic"] for r in rows] for m, rows in per.items()}, "frame id (test segments)",
               f"albedo rel. L1, {cfg.ablation.dynamic_fraction:.0%} most dynamic texels", frames=True)
    k, T, dev = best[1]
    c = min(cfg.ablation.crop_texels, T.shape[0])
    y0, x0 = _busiest_crop(dev, c)
    full = {m: _resize_to(pred.predict(m, k, 0).full, T.shape) for m in variants}
    where = f"{c}x{c} texels at ({x0}, {y0}) of {T.shape[1]}x{T.shape[0]}, test frame {data.frame_ids[k]}"
    for kind, sl in (("albedo", slice(0, 3)), ("normal", slice(3, 6))):
        crops = {"ground truth": T[y0:y0 + c, x0:x0 + c, sl]} | {m: full[m][y0:y0 + c, x0:x0 + c, sl] for m in variants}
        fig.texture_crops(figs / f"ablation_wrinkle_maps_crops_{kind}.png", f"Full-resolution {kind} crop: {where}",
                          crops, kind)
    crop = {"frame": data.frame_ids[k], "x0": x0, "y0": y0, "size": c, "map_size": list(T.shape[:2])}
    wr = {m: table[m] for m in ("ours", "no_wrinkle_maps") if m in table} | {"crop": crop}
    st = {m: table[m] for m in ("ours", "ours_static_tex") if m in table} | {
        "dynamic_fraction": cfg.ablation.dynamic_fraction}
    return wr, st


# ---------------------------------------------------------------------------------------------
def _lights(cfg, figs: Path, dome):
    from ..asset.renderer import LightSpec, write_procedural_envmaps

    rc = cfg.relight
    envs = write_procedural_envmaps(figs.parent / "envmaps", rc.envmap_height)
    led = rc.olat_led
    if led < 0:
        d = dome.led_pos / np.linalg.norm(dome.led_pos, axis=1, keepdims=True)
        led = int(np.argmax(d @ np.array([0.0, 0.26, 0.97])))
    L = [LightSpec("dome", name="dome_full"), LightSpec("olat", led=led, name=f"olat_led{led}")]
    L += [LightSpec("envmap", path=str(p), name=f"env_{n}") for n, p in envs.items()]
    L += [LightSpec("envmap", path=str(p), name=f"env_user_{Path(p).stem}") for p in rc.envmaps]
    L += [LightSpec("point", name="point", position=(0.3, 0.3, 0.8)),
          LightSpec("area", name="area", position=(-0.4, 0.2, 0.8), intensity=(3.0, 3.0, 3.0))]
    return L


def _relight(cfg, pred, data, run, ts, figs: Path, methods: list[str]) -> dict:
    from ..asset.renderer import orbit_camera, template_of
    from ..stage import load_dome
    from .relight import AssetFrame, maps_from_stack, render_frames

    rc = cfg.relight
    dome = load_dome(rc.dome)
    lights = _lights(cfg, figs, dome)
    tmpl = template_of(ts.template_mesh(), ts.geometry_uv_box)
    rough = ts.neutral_maps().roughness
    per = {}  # (method, light, view) -> [ImageMetrics]
    frames = _even(data.test_idx, rc.frames)
    for i, k in enumerate(progress(frames, desc="eval: relit renders")):
        fid = data.frame_ids[k]
        R, t = data.poses[k]
        centre = R @ np.asarray(data.norm.centre) + t
        crop_cam = ts.cameras(fid)[data.views[0]]
        cams = {"capture_" + data.views[0]: crop_cam.scaled(rc.size / crop_cam.width),
                "novel": orbit_camera(centre, 0.6, rc.novel_view[0], rc.novel_view[1], 26.0, rc.size)}
        truth_rough = run.maps(fid).roughness if hasattr(run, "maps") else rough
        G = data.norm.inverse(data.geometry[k].permute(1, 2, 0).numpy())
        T = _truth_stack(run, ts, fid)
        frames_ = {"truth": AssetFrame(G, maps_from_stack(T, truth_rough))}
        frames_["truth_reseeded"] = frames_["truth"]
        for m in methods:
            p = pred.predict(m, k, 0)
            frames_[m] = AssetFrame(data.norm.inverse(p.geometry), maps_from_stack(_resize_to(p.full, T.shape), rough))
        cells = render_frames(tmpl, (R, t), frames_, cams, lights, dome=dome, spp=rc.spp, seed=cfg.seed + 1 + fid,
                              reseed=("truth_reseeded",))
        for (L, v), rr in cells.items():
            mask = rr["truth"].alpha > 0.999
            for m in ["truth_reseeded", *methods]:
                per.setdefault((m, L, v), []).append(M.image_metrics(rr[m].rgb, rr["truth"].rgb, mask))
            if i == 0:
                fig.relit_panel(figs / f"relit_{L}_{v}.png", f"Relit test frame {fid}: {L}, view {v}",
                                rr["truth"].rgb, {m: rr[m].rgb for m in methods}, rr["truth"].alpha)
        if i == 0:
            for m in methods[:1]:
                fig.light_view_grid(figs / f"relit_grid_{m}.png", f"{m} vs ground truth, test frame {fid}: "
                                    "every lighting (rows) and view (columns)", cells, m)
    fields = ("psnr", "ssim", "flip_ldr", "flip_hdr")
    agg = lambda xs: {f: _mean([getattr(x, f) for x in xs]) for f in fields}  # noqa: E731
    by_light, by_view = {}, {}
    for (m, L, v), xs in per.items():
        by_light.setdefault(m, {}).setdefault(L, []).extend(xs)
        by_view.setdefault(m, {}).setdefault(v, []).extend(xs)
    return {"frames": [data.frame_ids[k] for k in frames], "lights": [L.label for L in lights],
            "size": rc.size, "spp": rc.spp,
            "noise_reference": "truth_reseeded: the truth rendered with other samples (Monte Carlo noise alone, "
                               "unshared samples); the methods share the truth's samples",
            "by_light": {m: {L: agg(x) for L, x in d.items()} for m, d in by_light.items()},
            "by_view": {m: {v: agg(x) for v, x in d.items()} for m, d in by_view.items()},
            "overall": {m: agg([x for xs in d.values() for x in xs]) for m, d in by_light.items()}}
