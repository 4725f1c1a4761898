"""Geometry recovery: face-region vertex error vs image resolution and number of views, and time.

Renders (diffcap.testing.mvrender, full-on dome as a constant environment) a sampled ICT identity
in 2 frames (neutral; expression + 9.3 deg / 7 mm head motion) from all 24 machine-vision cameras
at 1/8 size (324 x 256, the capture_default size), derives 1/16 by area-downsampling (exactly the
Camera.scaled grid), then runs the geometry pipeline for each (scale, view set) and prints
mean / p95 vertex error (mm), pose error and seconds per frame. Usage:

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_geometry.py [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

VIEW_SETS = {
    "8 (row 0 deg)": [f"mv{k:02d}" for k in range(8, 16)],
    "16 (rows 0, +20 deg)": [f"mv{k:02d}" for k in range(8, 24)],
    "24 (all)": [f"mv{k:02d}" for k in range(24)],
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--spp", type=int, default=16)
    args = ap.parse_args()
    from diffcap.core import mitsuba_env

    mitsuba_env.init("rgb")
    from diffcap.performer.facemodel import load_face_model
    from diffcap.recover.geometry import pipeline as G
    from diffcap.testing.mvrender import render_views
    from diffcap.testing.scenes import procedural_albedo, two_frame_face
    from diffcap.stage.dome import load_dome

    fm = load_face_model(None)
    ident, weights, poses = two_frame_face(fm)
    dome = load_dome("fastage")
    mv = dome.cameras_of("machine_vision")
    cams8 = G.select_cameras(mv, [], 1 / 8)
    alb = procedural_albedo(1024, 0)
    t0 = time.perf_counter()
    rendered, truth = {}, {}
    for f, wf in weights.items():
        m = fm.mesh(ident, wf, poses[f])
        truth[f] = m.positions
        rendered[f] = render_views(m, alb, cams8, spp=args.spp, seed=f)
    print(f"rendered 2 frames x 24 views at 324x256 in {time.perf_counter() - t0:.1f} s")
    rows = []
    for scale in (1 / 8, 1 / 16):
        for vname, names in VIEW_SETS.items():
            idx = [int(n[2:]) for n in names]
            cams = G.select_cameras(mv, names, scale)
            frames = []
            for f in (0, 1):
                imgs, masks = rendered[f]
                imgs, masks = imgs[idx], masks[idx]
                if scale != 1 / 8:
                    size = (cams[0].width, cams[0].height)
                    imgs = np.stack([cv2.resize(i, size, interpolation=cv2.INTER_AREA) for i in imgs])
                    masks = np.stack([cv2.resize(m, size, interpolation=cv2.INTER_AREA) for m in masks])
                frames.append((f, imgs, masks))
            t = time.perf_counter()
            res = G.recover_sequence(frames, cams, fm, G.GeometryConfig())
            dt = (time.perf_counter() - t) / 2
            err = G.error_table(res, truth, fm)
            pe = G.pose_errors(res, poses, poses[0])
            row = {"size": f"{cams[0].width}x{cams[0].height}", "views": vname,
                   "mean_mm": [round(e["mean_mm"], 3) for e in err], "p95_mm": [round(e["p95_mm"], 3) for e in err],
                   "rot_err_deg": round(pe[1]["rot_err_deg"], 3), "trans_err_mm": round(pe[1]["trans_err_mm"], 3),
                   "s_per_frame": round(dt, 2), "points": [e["points"] for e in err]}
            rows.append(row)
            print(f"{row['size']:>8}  {vname:<22} mean {row['mean_mm']} mm  p95 {row['p95_mm']} mm  "
                  f"pose {row['rot_err_deg']} deg / {row['trans_err_mm']} mm  {dt:.1f} s/frame", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
