"""``diffcap synth capture PRESET --performer DIR --out DIR`` and ``diffcap synth check DIR``."""
from __future__ import annotations

import sys
import time

from ..core.config import deep_merge, from_dict, load_preset, parse_override
from ..core.errors import InputError


def parse_frames(text: str | None):
    """``"A:B"`` -> range(A, B); ``"A"`` -> [A]; None -> None."""
    if text is None:
        return None
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            r = range(int(a or 0), int(b))
        else:
            r = range(int(text), int(text) + 1)
    except ValueError:
        raise InputError(f"--frames {text!r}: expected A:B (frame indices, B exclusive) or A") from None
    if len(r) == 0:
        raise InputError(f"--frames {text!r}: empty range")
    return r


def load_capture_config(preset: str, overrides=(), renderer: str | None = None):
    """Resolve a capture preset (+ ``key=value`` overrides) into a CaptureConfig."""
    from .config import CaptureConfig

    data = load_preset(preset, "synth")
    for o in overrides:
        data = deep_merge(data, parse_override(o))
    if renderer is not None:
        data["renderer"] = renderer
    return from_dict(CaptureConfig, data, where=f"synth/{preset}")


def _capture(args) -> int:
    from .dataset import capture

    cfg = load_capture_config(args.preset, args.set or (), args.renderer)
    t0 = time.perf_counter()
    run = capture(cfg, args.performer, args.out, parse_frames(args.frames), extra={"preset": str(args.preset)})
    print(f"wrote {run.path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def _check(args) -> int:
    from .dataset import check

    probs = check(args.dir)
    if probs:
        for p in probs:
            print(p, file=sys.stderr)
        print(f"{args.dir}: {len(probs)} problem(s)", file=sys.stderr)
        return 1
    print(f"{args.dir}: ok")
    return 0


def register(groups) -> None:
    sy = groups["synth"]
    p = sy.add_parser("capture", help="render what the dome's cameras record (polarized subframes + ground truth)")
    p.add_argument("preset", help="capture preset in synth/ (capture_tiny, capture_default, capture_paper) or a .toml")
    p.add_argument("--performer", required=True, help="performer run folder (diffcap synth performer)")
    p.add_argument("--out", required=True, help="output folder (rerun the same command to resume)")
    p.add_argument("--frames", default=None, help="A:B frame range (B exclusive); default: the preset's frames")
    p.add_argument("--renderer", choices=("fast", "reference"), default=None, help="override the preset's renderer")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a preset value (repeatable)")
    p.set_defaults(func=_capture)
    p = sy.add_parser("check", help="verify a capture folder: missing, corrupt or mismatched files")
    p.add_argument("dir", help="capture folder")
    p.set_defaults(func=_check)
