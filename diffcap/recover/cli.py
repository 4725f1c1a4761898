"""``diffcap recover photometric CAPTURE --out DIR`` and ``diffcap validate CAPTURE --out DIR``.

This module is shared with the geometry/stabilization commands: :func:`register` adds the
photometric ones, then those of :mod:`diffcap.recover.geometry_cli` when it exists.
"""
from __future__ import annotations

import time
from pathlib import Path

from ..core.cliargs import add_frames, add_set, parse_frames
from ..core.config import from_dict, resolve_preset

DEFAULT_PRESET = "photometric_head"


def load_eval_preset(preset: str, overrides=()):
    """(PhotometricConfig, ValidateConfig) of an ``eval/`` preset plus ``key=value`` overrides."""
    from .photometric import PhotometricConfig
    from .validate import ValidateConfig

    data = resolve_preset(preset, "eval", overrides)
    vdata = data.pop("validate", {})
    where = f"eval/{Path(str(preset)).stem}"
    return from_dict(PhotometricConfig, data, where=where), from_dict(ValidateConfig, vdata, where=f"{where}.validate")


def _photometric(args) -> int:
    from .photometric import run_photometric

    cfg, _ = load_eval_preset(args.preset, args.set)
    t0 = time.perf_counter()
    run = run_photometric(args.capture, args.out, cfg, parse_frames(args.frames), args.geometry, preset=str(args.preset))
    print(f"wrote {run.path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def _validate(args) -> int:
    from ..core.config import to_dict
    from ..core.runfolder import RunFolder
    from .photometric import run_photometric
    from .validate import validate

    cfg, vcfg = load_eval_preset(args.preset, args.set)
    out = Path(args.out)
    frames = parse_frames(args.frames)
    rec = args.recovered
    if rec is None:
        rec = out / "recovered"
        run_photometric(args.capture, rec, cfg, frames, args.geometry, preset=str(args.preset))
    run = RunFolder(out, "validate", {"photometric": to_dict(cfg), "validate": to_dict(vcfg)},
                    extra={"capture": str(Path(args.capture).resolve()), "recovered": str(Path(rec).resolve()),
                           "preset": str(args.preset)})
    t0 = time.perf_counter()
    m = validate(args.capture, rec, out, cfg, vcfg, frames, run_sweeps=not args.no_sweeps)
    run.finish()
    for f, fm in m["frames"].items():
        for c, e in fm["cameras"].items():
            print(f"frame {f} {c}: diffuse normal {e['diffuse_normal_g_deg']['mean']:.2f} deg, specular normal "
                  f"{e['specular_normal_deg']['mean']:.2f} deg, albedo |rel| G {e['albedo_rel']['G']['mean']:.3f}")
        print(f"frame {f} merged: tangent normal {fm['merged']['normal_tangent_deg']['mean']:.2f} deg, "
              f"albedo |rel| G {fm['merged']['albedo_rel']['G']['mean']:.3f}")
    print(f"wrote {out / 'report.md'} ({time.perf_counter() - t0:.1f} s)")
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

    v = groups["_top"].add_parser("validate", help="recovery error vs rendered truth: metrics JSON + report with figures")
    v.add_argument("capture", help="capture folder")
    v.add_argument("--recovered", default=None, help="output of 'recover photometric' (default: run it into OUT/recovered)")
    v.add_argument("--out", required=True, help="output folder")
    v.add_argument("--preset", default=DEFAULT_PRESET, help=f"eval/ preset or .toml (default {DEFAULT_PRESET})")
    add_frames(v)
    v.add_argument("--geometry", default=None, help="recovered meshes for the recovery run (default ground truth)")
    v.add_argument("--no-sweeps", action="store_true", help="skip the synthetic sweeps")
    add_set(v)
    v.set_defaults(func=_validate)

    import importlib

    try:
        geometry_cli = importlib.import_module(f"{__package__}.geometry_cli")
    except ModuleNotFoundError as exc:  # the geometry/stabilization engineer's commands, when present
        if exc.name != f"{__package__}.geometry_cli":
            raise
    else:
        geometry_cli.register(groups)
