"""CPU cost of reading one recorded high-speed subframe at the sensor's full size, by file layout.

    .venv/bin/python benchmarks/bench_subframe_reads.py CAPTURE [--camera hs00] [--k 3] [--repeats 3]

Takes subframe ``k`` of ``camera`` in the first frame of a rendered capture (any size; ``diffcap synth capture``
with ``components = true``), resizes its noise-free diffuse and specular parts to the camera's full sensor size in ``dome.toml``'s stage
(bilinear, OpenCV), records it with the capture's own sensor model
(:func:`diffcap.capture.camera_model.record`, the capture's config) and writes it the two ways a
capture has stored it:

- ``diffcap.capture/1``: ``rgb`` + ``radiance`` + ``diffuse`` + ``specular`` in one ZIP file (every
  scanline block holds every channel, so reading ``rgb`` decodes the truth too);
- ``diffcap.capture/2``: ``rgb`` alone, once per ``recorded_compression`` (zip, rle, none); the truth
  in its own file under ``truth/``.

Then it reads ``rgb`` as recovery does (:func:`diffcap.core.exr.read_layers`) and prints, per
layout, the minimum over ``--repeats`` reads of the process's CPU time and of the wall time, the file
size, and each layout's CPU ratio to the old one (all measured in this run).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture")
    ap.add_argument("--camera", default="hs00")
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import cv2

    from diffcap.capture import camera_model
    from diffcap.capture.config import CaptureConfig
    from diffcap.capture.truth import CaptureTruth
    from diffcap.core import exr
    from diffcap.core.config import from_dict, load_toml
    from diffcap.stage.schedule import subframes

    cap = CaptureTruth(args.capture)
    cam = cap.cameras[args.camera]
    cfg = from_dict(CaptureConfig, load_toml(Path(args.capture) / "config.toml"), "capture config.toml")
    full = cap.dome.camera(args.camera)  # the stage's own camera: its full sensor size
    size = (full.width, full.height)
    s = subframes(cap.dome)[args.k]
    f0 = cap.frames[0]
    dif, spe = (cv2.resize(p, size, interpolation=cv2.INTER_LINEAR)
                for p in cap.components(f0, cam, s.spec.pattern, s.spec.group))
    rec = camera_model.record(dif + spe, full, cfg.sensor, (cfg.seed, f0, 0, args.k))
    meta = camera_model.metadata(full, cfg.sensor)
    print(f"subframe k={args.k} of {args.camera}, {size[0]}x{size[1]}, exr threads {exr.THREADS}", flush=True)
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        files = {"v1 (one ZIP file, all layers)": exr.write_exr(Path(tmp) / "v1.exr", {
            "rgb": rec, "radiance": dif + spe, "diffuse": dif, "specular": spe}, metadata=meta)}
        for c in ("zip", "rle", "none"):
            files[f"v2 rgb alone, {c}"] = exr.write_exr(Path(tmp) / f"v2_{c}.exr", {"rgb": rec}, metadata=meta, compression=c)
        res = {}
        for name, p in files.items():
            cpu, wall = [], []
            for _ in range(args.repeats):
                c0, w0 = time.process_time(), time.perf_counter()
                img = exr.read_layers(p, {"rgb": "RGB"}, shape=(size[1], size[0]))["rgb"]
                cpu.append(time.process_time() - c0)
                wall.append(time.perf_counter() - w0)
            assert np.array_equal(img, rec)
            res[name] = min(cpu)
            print(f"{name}: {min(cpu):.3f} s CPU, {min(wall):.3f} s wall, {p.stat().st_size / 2**20:.0f} MiB", flush=True)
        base = next(iter(res.values()))
        for name, c in list(res.items())[1:]:
            print(f"CPU ratio {name} / v1: {c / base:.3f} (same run)")


if __name__ == "__main__":
    main()
