"""Retargeting table (Sec. 6.2) and video jitter (Sec. 6.1) on the toy set-up, where the truth is known.

    .venv/bin/python benchmarks/bench_apps.py --out runs/bench_apps [--seeds 0 1 2]
        [--finetune-steps 100] [--refine-map-steps 50] [--refine-steps 100] [--batch 4]
        [--checkpoint CKPT --data TRAINING_SET]

Without ``--checkpoint`` it builds the toy training set (40 frames, 3 views, spp 4) and trains the
``tiny`` preset on the shortened schedule of the tests. Per seed: the driver is toy identity
``1 + seed`` (other face shape and skin) with its own expression curves, lit by two other point
lights, filmed by ``diffcap.testing.footage.phone_camera``; fine-tuning sees driver frames 0-31,
the score uses frames 32-47: vertex RMSE (mm) against the original performer performing the
driver's weights, for the checkpoint as is, refinement alone (no fine-tuning), fine-tuning
without and with the discriminator. Then ``apply video`` on held-out footage of the performer
prints the jitter numbers. One line per measurement.

    .venv/bin/python benchmarks/bench_apps.py --out runs/bench_apps --ict [--seeds 0 1] [--oracle]
        [--ict-frames 32 16] [--variants finetune_no_disc finetune_disc]

``--ict``: the same evaluation with ICT Face Model identities. The original performer, its
training set and asset are those ``eval/protocol_tiny`` made before its 96-frame set (``performer_tiny`` seed 7, 24 frames,
4-frame segments, spp 4; the ``tiny`` preset on the shortened schedule); the driver of seed s is
the ICT performer of seed ``21 + s`` (its own identity, skin and script, 48 frames), filmed as
above; the target is the original identity with the driver's weights (head frame). Scores:
geometry-map RMSE (3D distance over the texels of the asset's G^2 map, the target's map resampled
as training resamples it) and vertex RMSE over the vertices the map drives; ``target_map_vtx``
is the vertex error of the exact target map itself (the G^2 map's sampling floor). ``--oracle``
adds the original performer's own 24 frames filmed the same way.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

SHORT = ["schedule.stage1_steps=200", "schedule.stage2_steps=50", "schedule.stage3_steps=100",
         "schedule.eval_interval=100"]
RUN = dict(n_frames=40, segment_length=4, seed=3)
DRIVER_LIGHTS = (((-0.3, 0.4, 0.5), (0.45, 0.42, 0.38)), ((0.4, -0.1, 0.4), (0.2, 0.22, 0.25)))


def _setup(out: Path):
    from diffcap.asset.train import load_config, train
    from diffcap.dataset.from_truth import BuildConfig, build_from_truth
    from diffcap.dataset.toy import ToyPerformer

    data = out / "toyset"
    if not (data / "index.json").is_file():
        build_from_truth(ToyPerformer(**RUN), data, BuildConfig(spp=4))
    ck = out / "tiny" / "last.pt"
    if not ck.is_file():
        train(load_config("tiny", SHORT), data, out / "tiny")
    return ck, data


def retarget_table(ck, data, out: Path, seed: int, args) -> dict[str, float]:
    from diffcap.apps.footage import face_crops, read_footage
    from diffcap.apps.retarget import RetargetConfig, predict_vertices, retarget, vertex_rmse_mm
    from diffcap.dataset.layout import PointLight
    from diffcap.dataset.toy import ToyPerformer, toy_positions
    from diffcap.testing.footage import phone_camera, render_footage

    drv = ToyPerformer(n_frames=48, segment_length=8, seed=11 + seed, identity=1 + seed)
    lights = [PointLight(p, i) for p, i in DRIVER_LIGHTS]
    d = out / f"seed{seed}"
    ft = render_footage(drv, d / "driver_ft.avi", phone_camera(), range(0, 32), lights, spp=8)
    ev = render_footage(drv, d / "driver_eval.avi", phone_camera(), range(32, 48), lights, spp=8)
    truth = np.stack([toy_positions(drv.grid, drv.weights(f)).reshape(-1, 3) for f in range(32, 48)])
    crops = face_crops(read_footage(ev), 32)[0]
    res = {"neutral_face": vertex_rmse_mm(np.repeat(toy_positions(drv.grid, np.zeros(3)).reshape(1, -1, 3), len(truth), 0), truth),
           "no_finetune": vertex_rmse_mm(predict_vertices(ck, crops), truth)}
    if args.oracle:  # the original performer filmed the same way, performing the same weights: no identity gap
        orig = ToyPerformer(n_frames=48, segment_length=8, seed=11 + seed, identity=0)
        oc = face_crops(read_footage(render_footage(orig, d / "original_eval.avi", phone_camera(), range(32, 48), lights,
                                                    spp=8)), 32)[0]
        res["original_filmed_same"] = vertex_rmse_mm(predict_vertices(ck, oc), truth)
    base = dict(seed=seed, finetune_steps=args.finetune_steps, batch_size=args.batch, adversarial=args.adversarial,
                anchor=args.anchor, refine_map_steps=args.refine_map_steps, refine_steps=args.refine_steps)
    variants = {"refine_only": {"finetune_steps": 0}, "finetune_no_disc": {"discriminator": False}, "finetune_disc": {}}
    for name in args.variants:
        kw = variants[name]
        t = time.perf_counter()
        p = retarget(ck, ft, d / name, RetargetConfig(**{**base, **kw}), data=str(data))
        res[name] = vertex_rmse_mm(predict_vertices(p, crops), truth)
        print(f"seed {seed} {name}: {res[name]:.3f} mm ({time.perf_counter() - t:.0f} s)", flush=True)
    return res


# -- ICT identities (--ict) ---------------------------------------------------------------------
ICT_PERFORMER = dict(preset="performer_tiny", seed=7, frames=24)  # protocol_tiny's performer as it was (24 frames)
ICT_DRIVER_SEED = 21  # driver of seed s: performer seed 21 + s (its own identity and script)


def _ict_performer(root: Path, seed: int, frames: int):
    from diffcap.core.config import from_dict, resolve_preset
    from diffcap.performer.config import PerformerConfig
    from diffcap.performer.run import PerformerRun
    from diffcap.performer.synth import synth_performer

    if not (root / "manifest.json").is_file() or json.loads((root / "manifest.json").read_text())["status"] != "complete":
        data = resolve_preset(ICT_PERFORMER["preset"], "synth")
        data.pop("description", None)
        data["frames"] = frames
        synth_performer(from_dict(PerformerConfig, data, "bench_apps"), root, seed, preset_name=ICT_PERFORMER["preset"])
    return PerformerRun.open(root)


def _ict_setup(out: Path):
    """protocol_tiny's earlier ICT performer (24 frames), training set and asset (ours, the shortened tiny schedule)."""
    from diffcap.asset.train import load_config, train
    from diffcap.dataset.from_truth import BuildConfig, build_from_truth

    perf = _ict_performer(out / "ict_performer", ICT_PERFORMER["seed"], ICT_PERFORMER["frames"])
    data = out / "ict_set"
    if not (data / "index.json").is_file():
        build_from_truth(perf, data, BuildConfig(spp=4, segment_length=4, chunk_segments=True))
    ck = out / "ict_tiny" / "last.pt"
    if not ck.is_file():
        train(load_config("tiny", SHORT + ["seed=0"]), data, out / "ict_tiny")
    return perf, ck, data


def _ict_target_maps(perf, weights, G: int) -> tuple[np.ndarray, np.ndarray]:
    """Geometry maps of ``perf``'s identity with each expression weight vector, head frame, as the
    asset is trained on them (the performer's map, then area-resampled to G with the mask kept
    where it is whole): (F, G, G, 3) metres, (F, G, G) bool."""
    import torch.nn.functional as F

    from diffcap.performer.geomap import geometry_map

    box, parts, size = perf.info["geomap_uv_box"], tuple(perf.info["geomap_parts"]), int(perf.info["geomap_size"])
    maps, masks = [], []
    for w in weights:
        P, m = geometry_map(perf.model.mesh(perf.identity, w, None), size, parts, box, return_mask=True)
        P = torch.from_numpy(np.ascontiguousarray(P * m[..., None], np.float32)).permute(2, 0, 1)[None]
        mk = F.interpolate(torch.from_numpy(m.astype(np.float32))[None, None], size=(G, G), mode="area")[0, 0] > 0.999
        maps.append(F.interpolate(P, size=(G, G), mode="area")[0].permute(1, 2, 0).numpy())
        masks.append(mk.numpy())
    return np.stack(maps), np.stack(masks)


def map_rmse_mm(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """RMS of the 3D distance over masked texels of geometry maps (F, G, G, 3) metres, mm."""
    d = (np.asarray(pred, np.float64) - truth)[mask]
    return float(np.sqrt((d ** 2).sum(-1).mean()) * 1000.0)


def _scores(ck, crops, truth_v, ids, truth_m, mask_m, prefix="") -> dict[str, float]:
    from diffcap.apps.predict import Asset
    from diffcap.apps.retarget import vertex_rmse_mm

    a = Asset.load(ck)
    g = a.decode(a.encode(a.images(crops)))[0]
    m = mask_m & (a.geometry_mask[None] > 0.5)
    return {prefix + "map": map_rmse_mm(g, truth_m, m), prefix + "vtx": vertex_rmse_mm(a.vertices(g), truth_v, ids)}


def ict_retarget_table(perf, ck, data, out: Path, seed: int, args) -> dict[str, float]:
    """The driver is ICT performer ``21 + seed`` (another identity, its own script), under other
    lights and the phone camera; the target is ``perf``'s identity with the driver's weights (the
    head frame). Scored on the vertices the geometry map drives (Asset.map_vertices)."""
    from diffcap.apps.footage import face_crops, read_footage
    from diffcap.apps.predict import Asset
    from diffcap.apps.retarget import RetargetConfig, retarget, vertex_rmse_mm
    from diffcap.dataset.layout import PointLight
    from diffcap.testing.footage import phone_camera, render_footage

    d = out / f"ict_seed{seed}"
    n_ft, n_ev = args.ict_frames
    drv = _ict_performer(d / "driver", ICT_DRIVER_SEED + seed, n_ft + n_ev)
    assert list(drv.info["expression_names"]) == list(perf.info["expression_names"])
    lights = [PointLight(p, i) for p, i in DRIVER_LIGHTS]
    ft = d / "driver_ft.avi"
    ev = d / "driver_eval.avi"
    if not ev.is_file():
        render_footage(drv, ft, phone_camera(), range(0, n_ft), lights, spp=8)
        render_footage(drv, ev, phone_camera(), range(n_ft, n_ft + n_ev), lights, spp=8)
    model = perf.model
    truth = np.stack([model.mesh(perf.identity, drv.weights(f), None).positions for f in range(n_ft, n_ft + n_ev)])
    asset = Asset.load(ck)
    ids = asset.map_vertices()
    assert truth.shape[1] == asset.template.n_vertices
    crops = face_crops(read_footage(ev), 32)[0]
    G = asset.model.cfg.geometry_size
    W = [drv.weights(f) for f in range(n_ft, n_ft + n_ev)]
    tm, tmask = _ict_target_maps(perf, W, G)
    n0, n0m = _ict_target_maps(perf, [np.zeros_like(W[0])], G)
    tmask &= n0m  # texels the neutral covers too: every row is scored on the same texels
    amask = tmask & (asset.geometry_mask[None] > 0.5)
    neutral = np.repeat(perf.neutral_mesh().positions[None], len(truth), 0)
    res = {"target_map_vtx": vertex_rmse_mm(asset.vertices(tm), truth, ids),  # the G^2 map's own floor
           "neutral_map": map_rmse_mm(np.repeat(n0, len(tm), 0), tm, amask),
           "neutral_vtx": vertex_rmse_mm(neutral, truth, ids), **_scores(ck, crops, truth, ids, tm, tmask, "as_is_")}
    if args.oracle:  # the original performer's own frames (its training performance) filmed the same way
        op = out / "ict_original_phone.avi"
        if not op.is_file():
            render_footage(perf, op, phone_camera(), range(perf.n_frames), lights, spp=8)
        fr = range(perf.n_frames)
        otruth = np.stack([perf.mesh(f, posed=False).positions for f in fr])
        om, omask = _ict_target_maps(perf, [perf.weights(f) for f in fr], G)
        omask &= n0m
        oc = face_crops(read_footage(op), 32)[0]
        res["orig_neutral_map"] = map_rmse_mm(np.repeat(n0, len(om), 0), om, omask & (asset.geometry_mask[None] > 0.5))
        res.update(_scores(ck, oc, otruth, ids, om, omask, "orig_as_is_"))
    print(f"ict seed {seed}: {len(ids)} scored vertices of {truth.shape[1]}; "
          + ", ".join(f"{k} {v:.3f} mm" for k, v in res.items()), flush=True)
    base = dict(seed=seed, finetune_steps=args.finetune_steps, batch_size=args.batch, adversarial=args.adversarial,
                anchor=args.anchor, refine_map_steps=args.refine_map_steps, refine_steps=args.refine_steps)
    variants = {"refine_only": {"finetune_steps": 0}, "finetune_no_disc": {"discriminator": False}, "finetune_disc": {}}
    for name in args.variants:
        t, c = time.perf_counter(), time.process_time()
        p = d / name / "refine" / "last.pt"
        if not p.is_file():
            p = retarget(ck, ft, d / name, RetargetConfig(**{**base, **variants[name]}), data=str(data))
        res.update(_scores(p, crops, truth, ids, tm, tmask, name + "_"))
        print(f"ict seed {seed} {name}: map {res[name + '_map']:.3f} mm, vertices {res[name + '_vtx']:.3f} mm "
              f"({time.perf_counter() - t:.0f} s wall, {time.process_time() - c:.0f} s CPU)", flush=True)
    return res


def _print_table(title: str, seeds, rows) -> None:
    print(title)
    cols = list(rows[0])
    print("seed " + " ".join(f"{c:>17s}" for c in cols), flush=True)
    for s, r in zip(seeds, rows):
        print(f"{s:4d} " + " ".join(f"{r[c]:17.3f}" for c in cols))
    print("mean " + " ".join(f"{np.mean([r[c] for r in rows]):17.3f}" for c in cols), flush=True)


def jitter_numbers(ck, out: Path) -> dict:
    from diffcap.apps.video import VideoConfig, apply_video
    from diffcap.dataset import crops
    from diffcap.dataset.toy import ToyPerformer
    from diffcap.testing.footage import render_footage

    run = ToyPerformer(**RUN)
    cam = crops.look_at_camera(np.array([0.03, 0.02, 0.6]), np.array([0.0, 0.0, 0.05]), 40.0, 160)
    frames = list(range(28, 40))
    p = render_footage(run, out / "perf_clip.avi", cam, frames, spp=8)
    r = apply_video(ck, p, out / "video", VideoConfig())
    truth = np.stack([run.head_mesh(f).positions for f in frames])
    tj = np.linalg.norm(np.diff(truth.astype(np.float64), axis=0), axis=2) * 1000
    rig = np.asarray(json.loads((out / "video" / "jitter.json").read_text())["n_rigid"])
    return {**r.jitter.__dict__, "truth_all_rms_mm": float(np.sqrt((tj ** 2).mean())), "n_rigid": int(rig),
            "vertex_rmse_mm": float(np.sqrt(((r.vertices - truth) ** 2).sum(-1).mean()) * 1000)}


def main() -> None:
    from diffcap.apps.retarget import RetargetConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--finetune-steps", type=int, default=100)
    ap.add_argument("--refine-map-steps", type=int, default=50)
    ap.add_argument("--refine-steps", type=int, default=100)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--adversarial", type=float, default=RetargetConfig.adversarial,
                    help="scale of the reversed gradient (RetargetConfig.adversarial)")
    ap.add_argument("--anchor", type=float, default=RetargetConfig.anchor, help="RetargetConfig.anchor")
    ap.add_argument("--oracle", action="store_true",
                    help="also score the original performer filmed like the driver (the identity gap)")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--data", default=None)
    ap.add_argument("--skip-retarget", action="store_true")
    ap.add_argument("--skip-jitter", action="store_true")
    ap.add_argument("--ict", action="store_true",
                    help="the ICT evaluation: protocol_tiny's earlier 24-frame ICT performer, drivers = other ICT identities")
    ap.add_argument("--ict-frames", type=int, nargs=2, default=[32, 16], metavar=("FINETUNE", "EVAL"),
                    help="driver frames for fine-tuning and for the score (--ict)")
    ap.add_argument("--variants", nargs="*", default=["refine_only", "finetune_no_disc", "finetune_disc"],
                    choices=["refine_only", "finetune_no_disc", "finetune_disc"])
    args = ap.parse_args()
    from diffcap.core import mitsuba_env

    mitsuba_env.init("rgb")
    torch.set_num_threads(1)
    out = Path(args.out)
    if args.ict:
        perf, ck, data = _ict_setup(out)
        rows = [ict_retarget_table(perf, ck, data, out, s, args) for s in args.seeds]
        _print_table("ICT retargeting: vertex RMSE vs the target (mm, map-driven vertices), driver clip held out",
                     args.seeds, rows)
        return
    ck, data = (Path(args.checkpoint), Path(args.data)) if args.checkpoint else _setup(out)
    if not args.skip_jitter:
        j = jitter_numbers(ck, out)
        print("jitter " + " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in j.items()), flush=True)
    if args.skip_retarget:
        return
    rows = [retarget_table(ck, data, out, s, args) for s in args.seeds]
    _print_table("retargeting vertex RMSE vs the target (mm), driver clip held out from fine-tuning", args.seeds, rows)


if __name__ == "__main__":
    main()
