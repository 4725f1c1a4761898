"""A timing input for ``bench_recover_e2e.py``: a rendered capture's recorded images resampled to
another sensor size, in the capture layout recovery reads (not a benchmark itself; prints nothing
but what it wrote).

At the paper's size a capture cannot be rendered on a small CPU machine (docs/SCALE.md: the first
4096x2304 subframe was unfinished after minutes), yet what a frame of ``recover photometric`` costs
there is set by the image size: 114 subframe reads of that size (uncompressed, as
``capture_paper`` writes them, the read does not depend on the content), flow and warps at that
size, the z-buffer and image maps at the merge's fraction of it, and the writes. This script takes a
capture rendered at a fraction of the sensor (``SRC``) and writes ``OUT`` with every high-speed
subframe's ``rgb`` layer resized by ``--scale`` (OpenCV, bilinear) and the cameras' intrinsics
rescaled as :meth:`diffcap.stage.cameras.Camera.scaled` rescales them, so geometry projects where
the image shows it. The images are smooth, not 4K renders: their content, noise and fine detail
are those of ``SRC``. Use it for time and memory, never for accuracy.

``OUT`` holds what recovery opens (calibration.yml, schedule.json, dome.toml, manifest.json's frame
list, the high-speed ``rgb`` images) and ``performer.json`` (for ``--geometry truth``); no MV
images, truth layers, ground-truth buffers or previews. Refuses to write into an existing folder.

    .venv/bin/python benchmarks/upsample_capture.py SRC OUT [--scale 8] [--compression none]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", help="a capture folder (diffcap synth capture)")
    ap.add_argument("out", help="new folder to write (must not exist)")
    ap.add_argument("--scale", type=float, default=8.0, help="image size factor (8: 512x288 -> 4096x2304)")
    ap.add_argument("--compression", default="none", help="EXR compression of the written images (capture_paper: none)")
    args = ap.parse_args(argv)

    from diffcap.capture.layout import CaptureFolder
    from diffcap.core import exr
    from diffcap.core.errors import ConfigError, InputError

    src, out = Path(args.src), Path(args.out)
    if out.exists():
        print(f"{out}: exists; give a new folder", file=sys.stderr)
        return 2
    if not (args.scale > 0) or args.compression not in exr.COMPRESSION:
        print(f"--scale must be > 0 and --compression one of {', '.join(exr.COMPRESSION)}", file=sys.stderr)
        return 2
    try:
        cap = CaptureFolder(src)
        cap.require_hs()
    except (ConfigError, InputError) as exc:
        print(exc, file=sys.stderr)
        return 2
    hs = [c.scaled(args.scale) for c in cap.hs]
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        _write(cap, src, tmp, hs, args)
    except (ConfigError, InputError, OSError) as exc:  # nothing half-written is left
        shutil.rmtree(tmp, ignore_errors=True)
        print(f"upsample_capture: {exc}", file=sys.stderr)
        return 2
    tmp.rename(out)
    print(f"wrote {out}: high-speed images at {hs[0].width}x{hs[0].height}")
    return 0


def _write(cap, src: Path, tmp: Path, hs, args) -> None:
    """Everything ``OUT`` holds, into ``tmp``."""
    import cv2
    import numpy as np
    from tqdm import tqdm

    from diffcap.capture.layout import RECORDED
    from diffcap.core import exr
    from diffcap.core.atomic import write_text
    from diffcap.stage.cameras import write_calibration

    write_calibration(hs, tmp / "calibration.yml")
    for name in ("schedule.json", "dome.toml", "performer.json"):  # performer.json: only for --geometry truth
        if (src / name).is_file():
            shutil.copy2(src / name, tmp / name)
    write_text(tmp / "manifest.json", json.dumps(
        {"format": "diffcap.capture/2", "frames": list(cap.frames),
         "note": f"timing input: {src} with its high-speed images resized x{args.scale:g} (benchmarks/upsample_capture.py)"},
        indent=1))
    size = {c.name: (c.width, c.height) for c in hs}
    images = [p for f in cap.frames for cam in cap.hs for p in sorted((cap.frame_dir(f) / "hs" / cam.name).glob("*.exr"))]
    for p in tqdm(images, desc="upsample", unit="image"):
        img = exr.read_layers(p, [RECORDED])[RECORDED]
        big = cv2.resize(np.ascontiguousarray(img, np.float32), size[p.parent.name], interpolation=cv2.INTER_LINEAR)
        exr.write_exr(tmp / p.relative_to(src), {RECORDED: big}, metadata=exr.read_metadata(p), compression=args.compression)


if __name__ == "__main__":
    sys.exit(main())
