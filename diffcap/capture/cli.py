"""``diffcap synth capture PRESET --performer DIR --out DIR`` and ``diffcap synth check DIR``."""
from __future__ import annotations

import sys
import time

from ..core.cliargs import add_frames, add_out, add_set, parse_frames
from ..core.config import from_dict, resolve_preset
from ..core.raytasks import add_ray


def load_capture_config(preset: str, overrides=(), renderer: str | None = None):
    """Resolve a capture preset (+ ``key=value`` overrides) into a CaptureConfig."""
    from .config import CaptureConfig

    data = resolve_preset(preset, "synth", overrides)
    if renderer is not None:
        data["renderer"] = renderer
    return from_dict(CaptureConfig, data, where=f"synth/{preset}")


def _capture(args) -> int:
    from .dataset import capture

    from ..core.runfolder import prepare_out

    cfg = load_capture_config(args.preset, args.set or (), args.renderer)
    prepare_out(args.out, "synth.capture", args.force)
    t0 = time.perf_counter()
    run = capture(cfg, args.performer, args.out, parse_frames(args.frames), extra={"preset": str(args.preset)},
                  ray=args.ray, ray_cpus=args.ray_cpus)
    print(f"wrote {run.path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def _check(args) -> int:
    from .dataset import check

    probs = check(args.dir)
    if probs:
        for p in probs:
            print(p, file=sys.stderr)
        print(f"{args.dir}: {len(probs)} problem(s)", file=sys.stderr)
        return 2
    print(f"{args.dir}: ok")
    return 0


def register(groups) -> None:
    sy = groups["synth"]
    p = sy.add_parser("capture", help="render what the dome's cameras record (polarized subframes + ground truth)")
    p.add_argument("preset", help="capture preset in synth/ (capture_tiny, capture_default, capture_paper) or a .toml")
    p.add_argument("--performer", required=True, help="performer run folder (diffcap synth performer)")
    add_out(p, "capture folder to write")
    add_frames(p, "the preset\'s frames")
    p.add_argument("--renderer", choices=("fast", "reference"), default=None, help="override the preset's renderer")
    add_ray(p)
    add_set(p)
    p.set_defaults(func=_capture)
    p = sy.add_parser("check", help="verify a capture folder: missing, corrupt or mismatched files (exit 2 if any)")
    p.add_argument("dir", help="capture folder")
    p.set_defaults(func=_check)
