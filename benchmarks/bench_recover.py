"""Time and peak memory of recovering one 4096 x 4096 UV frame merged from the three 4K views.

Inputs are synthesized (no rendering): the ICT neutral head (the built-in head without the ICT
files) as geometry, and for each of the three high-speed cameras at full 4096 x 2304 resolution
a plausible pattern stack (Lambertian shading of the z-buffered geometry under the dome's
patterns, closed form; plus a specular-sized parallel excess), saved as .npy in a temporary
folder and loaded by the merge one view at a time (as ``recover photometric`` streams views);
the loading time is printed apart and not counted. What is timed is ``uvmerge.merge_uv``: per-texel geometry, per-view z-buffer (1/4 resolution), projection,
visibility and weights, bilinear sampling of the 14 pattern images, the full recovery math
(separation with the group ratio, per-channel diffuse normals with near-field iterations,
specular normals, albedo, specular intensity) and the weighted merge + tangent bake. The UV
rasterization (topology only, once per run) and the dome tables (once per dome) are timed apart.
The merge runs ``--frames`` times: the first frame of a process pays the Dr.Jit kernel compile
(unless ``~/.drjit`` caches it), later frames are what a sequence costs per frame.

Run:  .venv/bin/python benchmarks/bench_recover.py [--size 4096] [--scale 1.0] [--backend drjit|numpy]
      [--compare-numpy] [--image-maps] [--frames N]
Goal: <= 10 s on 2 CPU cores (the 4K merge goal). Prints seconds, the ratio to the goal and peak RSS (MB).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace

import numpy as np


def fake_stacks(cam, mesh, dome, ctx, rng):
    """Closed-form Lambertian pattern images of the z-buffered mesh (distant dome table), float32 (7, H, W, 3)."""
    from diffcap.recover.photometric import normals as nrm
    from diffcap.recover.photometric.pipeline import surface_image
    from diffcap.performer.raster import rasterize
    from diffcap.recover.photometric.uvmerge import project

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


class RssPeak:
    """Peak resident memory (MB) of this process while the ``with`` block runs (sampled every 5 ms)."""

    def __enter__(self):
        import threading

        self.peak, self._stop = rss_mb(), threading.Event()

        def sample():
            while not self._stop.wait(0.005):
                self.peak = max(self.peak, rss_mb())

        self._t = threading.Thread(target=sample, daemon=True)
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, rss_mb())


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=4096, help="UV map size")
    ap.add_argument("--scale", type=float, default=1.0, help="camera scale (1 = 4096 x 2304)")
    ap.add_argument("--iterations", type=int, default=None, help="diffuse-normal iterations (default: preset)")
    ap.add_argument("--preset", default="photometric_paper")
    ap.add_argument("--threads", type=int, default=2, help="numpy path: tiles in parallel")
    ap.add_argument("--backend", default="drjit", choices=("drjit", "numpy"))
    ap.add_argument("--frames", type=int, default=2, help="frames merged in a row (the first compiles the kernels)")
    ap.add_argument("--image-maps", action="store_true",
                    help="also time what `recover photometric` adds per view with image_maps on: the position "
                         "image and the image-space recovery (printed apart)")
    ap.add_argument("--compare-numpy", action="store_true",
                    help="also run the numpy reference path once: speed ratio and largest difference")
    args = ap.parse_args()

    from diffcap.performer.facemodel import load_face_model
    from diffcap.recover.photometric import samples as core
    from diffcap.recover.photometric import fused
    from diffcap.recover.photometric import uvmerge as um
    from diffcap.recover.cli import load_eval_preset
    from diffcap.stage import load_dome

    cfg, _ = load_eval_preset(args.preset)
    rcfg = cfg.recovery if args.iterations is None else replace(cfg.recovery, iterations=args.iterations)
    mcfg = replace(cfg.merge, size=args.size, threads=args.threads, backend=args.backend)
    dome = load_dome("fastage")
    if rcfg.shadowing:  # shadow rays against the head (recover/photometric/visibility.py) need a Mitsuba variant
        from diffcap.core import mitsuba_env

        mitsuba_env.init("rgb")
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
    with tempfile.TemporaryDirectory(prefix="bench_recover_") as tmp:
        # the views' pattern stacks go to disk, so the merge holds one view at a time, as `recover photometric` does
        t = time.perf_counter()
        files = []
        for i, c in enumerate(cams):
            cross, par = fake_stacks(c, mesh, dome, ctx, rng)
            files.append((os.path.join(tmp, f"cross{i}.npy"), os.path.join(tmp, f"par{i}.npy")))
            np.save(files[-1][0], cross)
            np.save(files[-1][1], par)
            del cross, par
        t_inp = time.perf_counter() - t
        load_s, image_s = [0.0], [0.0]
        from diffcap.recover.photometric.pipeline import recover_image, surface_image

        def loader(cam, fc, fp, backend):
            def load():
                t0 = time.perf_counter()
                out = np.load(fc), np.load(fp)
                load_s[0] += time.perf_counter() - t0
                if args.image_maps:  # as recover_frame does with image_maps on (the maps are written, then dropped)
                    t0 = time.perf_counter()
                    pos, mask = surface_image(cam, mesh, backend)
                    recover_image(cam, *out, pos, mask, ctx, backend)
                    image_s[0] += time.perf_counter() - t0
                return out
            return load

        def run(merge_cfg, timings=None):
            views = [(c, loader(c, *f, merge_cfg.backend)) for c, f in zip(cams, files)]
            load_s[0] = image_s[0] = 0.0
            with RssPeak() as mem:
                t0 = time.perf_counter()
                if merge_cfg.backend == "drjit" and timings is not None:
                    maps = fused.merge(views, mesh, lay, ctx, merge_cfg, timings=timings)
                else:
                    maps = um.merge_uv(views, mesh, lay, ctx, merge_cfg)
                total = time.perf_counter() - t0
            return maps, total - load_s[0] - image_s[0], load_s[0], mem.peak

        print(f"UV {args.size}^2, cameras {cams[0].width}x{cams[0].height} x{len(cams)}, texels {len(lay.index)}, "
              f"diffuse iterations {rcfg.iterations}, backend {args.backend}, {os.cpu_count()} CPUs")
        print(f"dome tables (once per dome): {t_ctx:.2f} s")
        print(f"UV rasterization (once per topology): {t_lay:.2f} s")
        print(f"synthetic inputs, written to disk (not timed): {t_inp:.2f} s")
        base = rss_mb()
        best, maps = None, None
        for k in range(max(1, args.frames)):
            steps = {} if args.backend == "drjit" else None
            maps = None  # the previous frame's maps are written out and dropped in a real run
            maps, sec, load, peak = run(mcfg, steps)
            what = "first frame (compiles the kernels unless cached on disk)" if k == 0 else "next frame"
            print(f"merge_uv, {what}: {sec:.2f} s (+ {load:.2f} s reading the 3 views' .npy stacks), "
                  f"peak RSS {peak:.0f} MB ({base:.0f} MB before)")
            if args.image_maps:
                print(f"   + image maps (position image and image-space recovery, 3 views): {image_s[0]:.2f} s")
            if steps:
                steps.pop("view input", None)  # the loader: reading, and the image maps when asked
                print("   " + ", ".join(f"{n} {v:.2f} s" for n, v in steps.items()))
            best = sec if best is None else min(best, sec)
        print(f"recovered texels: {100 * (maps.weight > 0).sum() / len(lay.index):.1f}%")
        print(f"goal <= 10 s: {best:.2f} s = {best / 10:.2f} x the goal")
        if args.compare_numpy and args.backend != "numpy":
            import drjit as dr

            dr.flush_malloc_cache()  # give Dr.Jit's cached blocks back before the numpy path allocates its own
            ref, sec_np, _, peak_np = run(replace(mcfg, backend="numpy"))
            ok = ref.weight > 0
            from diffcap.recover.photometric.normals import angle_deg

            dn = angle_deg(ref.normal[ok], maps.normal[ok])
            da = np.abs(ref.albedo[ok] - maps.albedo[ok]).max()
            rel = np.abs(maps.albedo[ok] / np.maximum(ref.albedo[ok], 1e-6) - 1).max(-1)
            print(f"numpy path: {sec_np:.2f} s, peak RSS {peak_np:.0f} MB; speed-up {sec_np / best:.1f}x")
            print(f"   fused vs numpy, normal difference (deg): mean {dn.mean():.4f}, p99 {np.percentile(dn, 99):.3f}, "
                  f"p99.9 {np.percentile(dn, 99.9):.3f}, max {dn.max():.3f}; albedo relative difference: "
                  f"p99 {np.percentile(rel, 99):.1e}, max {rel.max():.1e} (abs. max {da:.1e}); "
                  f"same recovered texels: {bool(np.array_equal(ok, maps.weight > 0))}")


if __name__ == "__main__":
    main()
