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
    ap.add_argument("--variants", nargs="+", default=["refine_only", "finetune_no_disc", "finetune_disc"],
                    choices=["refine_only", "finetune_no_disc", "finetune_disc"])
    args = ap.parse_args()
    from diffcap.core import mitsuba_env

    mitsuba_env.init("rgb")
    torch.set_num_threads(1)
    out = Path(args.out)
    ck, data = (Path(args.checkpoint), Path(args.data)) if args.checkpoint else _setup(out)
    if not args.skip_jitter:
        j = jitter_numbers(ck, out)
        print("jitter " + " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in j.items()), flush=True)
    if args.skip_retarget:
        return
    rows = [retarget_table(ck, data, out, s, args) for s in args.seeds]
    print("retargeting vertex RMSE vs the target (mm), driver clip held out from fine-tuning")
    cols = list(rows[0])
    print("seed " + " ".join(f"{c:>17s}" for c in cols), flush=True)
    for s, r in zip(args.seeds, rows):
        print(f"{s:4d} " + " ".join(f"{r[c]:17.3f}" for c in cols))
    print("mean " + " ".join(f"{np.mean([r[c] for r in rows]):17.3f}" for c in cols))


if __name__ == "__main__":
    main()
