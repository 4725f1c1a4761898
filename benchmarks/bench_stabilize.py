"""Texture stabilization: injected-drift removal (texels) and training time.

Ground-truth aligned albedo sequences come from a performer run (``--performer DIR``, its
frames' albedo maps, the neutral maps as N), from textures recovered from a rendered capture
(``--recovered DIR``, ``recover photometric`` output with ground-truth geometry, frame 0 as N),
or, without either, the procedural sequence of the tests. Known smooth UV drifts (``--drift`` texels RMS, a new field per frame) are injected,
then the residual misalignment |F(x) + d(x + F(x))| is printed for: DIS optical flow alone (F0),
Phi refining F0 (the default), and Phi without F0 (``init_flow="none"``). Usage:

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_stabilize.py [--performer DIR] [--size 128]
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np


def sequence(args):
    from diffcap.recover.stabilize import model as S

    if args.recovered:
        from diffcap.recover.stabilize.run import _frames_of, read_maps
        from pathlib import Path

        root = Path(args.recovered)
        fr = _frames_of(root)
        maps = [read_maps(root, f) for f in fr]
        rs = lambda a: cv2.resize(np.ascontiguousarray(a), (args.size, args.size), interpolation=cv2.INTER_AREA)  # noqa: E731
        N = rs(maps[0]["albedo"])
        G = np.stack([rs(m["albedo"]) for m in maps])
        valid = rs((maps[0]["weight"] > 0).astype(np.float32)) > 0.99
    elif args.performer:
        from diffcap.performer.run import PerformerRun

        run = PerformerRun.open(args.performer)
        N = run.neutral_maps().albedo
        G = [run.maps(f).albedo for f in range(run.n_frames)]
        box = run.info.get("geomap_uv_box", [0, 0, 1, 1])
        # the face tile of the atlas, resized
        H, W = N.shape[:2]
        r0, r1 = int(round((1 - box[3]) * H)), int(round((1 - box[1]) * H))
        c0, c1 = int(round(box[0] * W)), int(round(box[2] * W))
        cut = lambda a: cv2.resize(np.ascontiguousarray(a[r0:r1, c0:c1]), (args.size, args.size), interpolation=cv2.INTER_AREA)  # noqa: E731
        N, G = cut(N), np.stack([cut(g) for g in G])
    else:
        from diffcap.testing.scenes import aligned_albedo_sequence

        N, G = aligned_albedo_sequence(args.size, args.frames)
    D = np.stack([S.smooth_drift(args.size, args.drift, seed=t) for t in range(len(G))])
    A = np.stack([S.warp_np(g, d) for g, d in zip(G, D)])
    mask = np.zeros((args.size, args.size), np.float32)
    b = max(2, args.size // 16)
    mask[b:-b, b:-b] = 1
    mask *= (N.mean(-1) > 0.02)
    if args.recovered:
        mask *= valid
    return A, N.astype(np.float32), D, mask


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--performer", default=None)
    ap.add_argument("--recovered", default=None, help="'recover photometric' output: drift its recovered albedo")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--drift", type=float, default=2.0)
    ap.add_argument("--iterations", type=int, default=200)
    args = ap.parse_args()
    from diffcap.recover.stabilize import model as S

    A, N, D, mask = sequence(args)

    def report(name, F):
        r = [S.residual_misalignment(F[t], D[t], mask) for t in range(len(A))]
        b, a = np.mean([x["before_mean"] for x in r]), np.mean([x["after_mean"] for x in r])
        print(f"{name:<28} before {b:.3f} texels  after {a:.3f} texels  ratio {b / a:.2f}", flush=True)

    cfg = S.StabilizeConfig(iterations=args.iterations)
    report("DIS flow alone (F0)", S.initial_flows(A, N, mask, cfg))
    for init in ("dis", "none"):
        c = S.StabilizeConfig(iterations=args.iterations, init_flow=init)
        t = time.perf_counter()
        net, hist = S.train(A, N, mask, c)
        dt = time.perf_counter() - t
        F, _ = S.predict(net, A, N, mask)
        report(f"Phi, init_flow={init} ({dt:.0f} s)", F)
        print(f"    L_fid {hist[0]['fid']:.4f} -> {hist[-1]['fid']:.4f}")


if __name__ == "__main__":
    main()
