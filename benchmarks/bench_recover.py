"""Time and peak memory of recovering one 4096 x 4096 UV frame merged from the three 4K views.

Inputs are made in memory (no EXR reading, no rendering): the ICT neutral head (the built-in
head without the ICT files) as geometry, and for each of the three high-speed cameras at full
4096 x 2304 resolution a plausible pattern stack (Lambertian shading of the z-buffered geometry
under the dome's patterns, closed form; plus a specular-sized parallel excess). What is timed is
``uvmerge.merge_uv``: per-texel geometry, per-view z-buffer (1/4 resolution), projection,
visibility and weights, bilinear sampling of the 14 pattern images, the full recovery math
(separation with the group ratio, per-channel diffuse normals with near-field iterations,
specular normals, albedo, specular intensity) and the weighted merge + tangent bake. The UV
rasterization (topology only, once per run) and the dome tables (once per dome) are timed apart.

Run:  .venv/bin/python benchmarks/bench_recover.py [--size 4096] [--scale 1.0] [--iterations 8]
Goal: <= 10 s on 2 CPU cores (issue 5). Prints seconds and peak RSS (MB).
"""
from __future__ import annotations

import argparse
import resource
import time
from dataclasses import replace

import numpy as np


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def fake_stacks(cam, mesh, dome, ctx, rng):
    """Closed-form Lambertian pattern images of the z-buffered mesh (distant dome table), float32 (7, H, W, 3)."""
    from diffcap.recover import normals as nrm
    from diffcap.recover.photometric import surface_image
    from diffcap.performer.raster import rasterize
    from diffcap.recover.uvmerge import project

    xy, z = project(cam, mesh.positions)
    F = mesh.faces[(z[mesh.faces] > 1e-3).all(1)]
    r = rasterize(xy[F], cam.height, cam.width, depth=-z[F])
    m = r.tri >= 0
    N = mesh.vertex_normals()
    n = nrm.normalize(np.einsum("hwk,hwkc->hwc", r.bary, N[F][np.maximum(r.tri, 0)]).reshape(-1, 3)[m.ravel()])
    t = ctx.response.lookup(n.astype(np.float32))
    g, T = t[:, 0:3], t[:, 3]
    full = np.maximum(T, 0)
    pats = [full] + [np.maximum((full + g[:, a]) / 2, 0) for a in range(3)] + [np.maximum((full - g[:, a]) / 2, 0) for a in range(3)]
    rho = np.array([0.55, 0.4, 0.3], np.float32)
    cross = np.zeros((7, cam.height * cam.width, 3), np.float32)
    for k, p in enumerate(pats):
        cross[k, m.ravel()] = (0.25 * p)[:, None] * rho
    par = cross * np.float32(1.03)
    return cross.reshape(7, cam.height, cam.width, 3), par.reshape(7, cam.height, cam.width, 3)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=4096, help="UV map size")
    ap.add_argument("--scale", type=float, default=1.0, help="camera scale (1 = 4096 x 2304)")
    ap.add_argument("--iterations", type=int, default=None, help="diffuse-normal iterations (default: preset)")
    ap.add_argument("--preset", default="photometric_paper")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    from diffcap.performer.facemodel import load_face_model
    from diffcap.recover import core, uvmerge as um
    from diffcap.recover.cli import load_eval_preset
    from diffcap.stage import load_dome

    cfg, _ = load_eval_preset(args.preset)
    rcfg = cfg.recovery if args.iterations is None else replace(cfg.recovery, iterations=args.iterations)
    mcfg = replace(cfg.merge, size=args.size, threads=args.threads)
    dome = load_dome("fastage")
    t = time.perf_counter()
    ctx = core.Context.build(dome, rcfg)
    t_ctx = time.perf_counter() - t
    try:
        mesh = load_face_model(None).neutral_mesh()
    except Exception:  # noqa: BLE001 - no ICT files: the built-in head
        mesh = load_face_model("builtin").neutral_mesh()
    cams = [c.scaled(args.scale) if args.scale != 1.0 else c for c in dome.cameras_of("high_speed")]
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    lay = um.texel_layout(mesh, args.size, mcfg.parts)
    t_lay = time.perf_counter() - t
    t = time.perf_counter()
    inputs = [fake_stacks(c, mesh, dome, ctx, rng) for c in cams]
    t_inp = time.perf_counter() - t
    base = peak_mb()
    views = [(c, s[0], s[1]) for c, s in zip(cams, inputs)]
    t = time.perf_counter()
    maps = um.merge_uv(views, mesh, lay, ctx, mcfg)
    t_merge = time.perf_counter() - t
    print(f"UV {args.size}^2, cameras {cams[0].width}x{cams[0].height} x{len(cams)}, texels {len(lay.index)} "
          f"({100 * (maps.weight > 0).sum() / len(lay.index):.1f}% recovered), diffuse iterations {rcfg.iterations}")
    print(f"dome tables (once per dome): {t_ctx:.2f} s")
    print(f"UV rasterization (once per topology): {t_lay:.2f} s")
    print(f"synthetic inputs (not timed): {t_inp:.2f} s")
    print(f"merge_uv (one frame, 3 views): {t_merge:.2f} s   [goal <= 10 s on 2 cores]")
    print(f"peak RSS: {peak_mb():.0f} MB (before merge, with the 3 views' 14 images each in memory: {base:.0f} MB)")


if __name__ == "__main__":
    main()
