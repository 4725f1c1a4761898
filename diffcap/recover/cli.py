"""``diffcap recover photometric CAPTURE --out DIR``; :func:`register` also adds the geometry and
stabilization commands of :mod:`diffcap.recover.cli_geometry`."""
from __future__ import annotations

import time
from pathlib import Path

from ..core.cliargs import add_frames, add_set, parse_frames
from ..core.config import from_dict, resolve_preset

DEFAULT_PRESET = "photometric_head"


def load_eval_preset(preset: str, overrides=()):
    """(PhotometricConfig, the preset's ``[validate]`` table as a dict) of an ``eval/`` preset plus
    ``key=value`` overrides; the ``[validate]`` table is read by :mod:`diffcap.validation`."""
    from .photometric.pipeline import PhotometricConfig

    data = resolve_preset(preset, "eval", overrides)
    vdata = data.pop("validate", {})
    where = f"eval/{Path(str(preset)).stem}"
    return from_dict(PhotometricConfig, data, where=where), vdata


def _photometric(args) -> int:
    from .photometric.pipeline import run_photometric

    cfg, _ = load_eval_preset(args.preset, args.set)
    t0 = time.perf_counter()
    run = run_photometric(args.capture, args.out, cfg, parse_frames(args.frames), args.geometry, preset=str(args.preset))
    print(f"wrote {run.path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def register(groups) -> None:
    rc = groups["recover"]
    p = rc.add_parser("photometric", help="polarized gradient illumination -> albedo, specular, normal UV maps per frame")
    p.add_argument("capture", help="capture folder (diffcap synth capture, or your own in the same layout)")
    p.add_argument("--out", required=True, help="output folder; rerun into it with the same config to resume "
                                                 "(complete frames are skipped)")
    p.add_argument("--preset", default=DEFAULT_PRESET, help=f"eval/ preset or .toml (default {DEFAULT_PRESET})")
    add_frames(p)
    p.add_argument("--geometry", default=None, help="folder of recovered meshes (fNNNN.ply); default ground truth")
    add_set(p)
    p.set_defaults(func=_photometric)

    from . import cli_geometry

    cli_geometry.register(groups)
