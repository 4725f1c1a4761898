"""Performer benchmark: ICT load (cold / cached), texture generation at 1K and 4K (neutral and
one dynamic frame), geometry-map round-trip error. Prints numbers; no assertions.

    .venv/bin/python benchmarks/bench_performer.py [--sizes 1024 4096]
"""
from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096])
    args = ap.parse_args()
    os.environ.setdefault("DIFFCAP_NO_PROGRESS", "1")
    from diffcap.performer import facemodel as fm
    from diffcap.performer import geomap
    from diffcap.performer.textures import TextureConfig, neutral_textures
    from diffcap.performer.wrinkles import WrinkleConfig, dynamic_maps, wrinkle_fields

    with tempfile.TemporaryDirectory() as cache:
        os.environ["DIFFCAP_CACHE"] = cache
        t = time.perf_counter()
        fm.load_face_model()
        cold = time.perf_counter() - t
        fm._load_cached.cache_clear()
        t = time.perf_counter()
        model = fm.load_face_model()
        cached = time.perf_counter() - t
    print(f"ICT load: cold {cold:.2f} s, cached (npz) {cached:.3f} s")

    mesh = model.neutral_mesh(model.sample_identity(0))
    w = np.zeros(model.n_expressions, np.float32)
    t = time.perf_counter()
    for _ in range(20):
        model.positions(None, np.random.default_rng(0).random(model.n_expressions).astype(np.float32))
    print(f"mesh evaluation (53 shapes + 20 identity): {(time.perf_counter() - t) / 20 * 1000:.1f} ms")

    for region, parts, box in (("face tile", ("face",), fm.FACE_UV_BOX), ("whole atlas, skin", ("skin",), (0, 0, 1, 1))):
        for S in (256, 512):
            e = geomap.round_trip_error(mesh, S, parts, box) * 1000
            print(f"geometry map {S}^2 ({region}) round trip: mean {e.mean():.3f} mm, median {np.median(e):.3f}, "
                  f"p95 {np.percentile(e, 95):.3f}, max {e.max():.2f} mm over {len(e)} vertices")

    for n in ("browInnerUp_L", "browInnerUp_R", "mouthSmile_L", "mouthSmile_R", "eyeSquint_L", "eyeSquint_R"):
        w[model.expression_index(n)] = 1.0
    frame = model.mesh(model.sample_identity(0), w)
    for S in args.sizes:
        t = time.perf_counter()
        maps, layers = neutral_textures(mesh, mesh.positions[model.landmarks], TextureConfig(size=S), seed=0)
        tn = time.perf_counter() - t
        t = time.perf_counter()
        fields = wrinkle_fields(mesh, frame, layers, WrinkleConfig())
        dynamic_maps(maps, layers, fields)
        td = time.perf_counter() - t
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"textures {S}^2: neutral {tn:.2f} s, one dynamic frame {td:.2f} s (peak RSS {rss:.0f} MB)")
        del maps, layers, fields


if __name__ == "__main__":
    main()
