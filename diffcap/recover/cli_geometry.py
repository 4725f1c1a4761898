"""``diffcap recover geometry CAPTURE --out DIR`` and ``diffcap recover stabilize RECOVERED --out DIR``.

Registered by :mod:`diffcap.recover.cli` beside the photometric command.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from ..core.cliargs import add_frames, add_out, add_set, parse_frames
from ..core.runfolder import prepare_out
from ..core.config import from_dict, resolve_preset

GEOMETRY_PRESET = "geometry_default"
STABILIZE_PRESET = "stabilize_default"


def load_run_preset(cls, preset: str, overrides=()):
    """A run config ``cls`` from an ``eval/`` preset plus ``key=value`` overrides."""
    data = resolve_preset(preset, "eval", overrides)
    data.pop("description", None)
    return from_dict(cls, data, where=f"eval/{Path(str(preset)).stem}")


def _geometry(args) -> int:
    from .geometry.run import GeometryRunConfig, run_geometry

    cfg = load_run_preset(GeometryRunConfig, args.preset, args.set)
    if args.template:
        cfg = dataclasses.replace(cfg, model=str(args.template))
    prepare_out(args.out, "recover.geometry", args.force)
    t0 = time.perf_counter()
    run, results, m = run_geometry(args.capture, args.out, cfg, parse_frames(args.frames), preset=str(args.preset))
    for f, rms in zip(m["frames"], m["fit_rms_mm"]):
        print(f"frame {f}: template fit RMS {rms:.2f} mm")
    print(f"wrote {run.path} ({len(results)} frames, {time.perf_counter() - t0:.1f} s); errors vs truth: "
          f"diffcap validate CAPTURE --geometry-run {run.path} --out DIR")
    return 0


def _stabilize(args) -> int:
    from .stabilize.run import StabilizeRunConfig, run_stabilize

    cfg = load_run_preset(StabilizeRunConfig, args.preset, args.set)
    prepare_out(args.out, "recover.stabilize", args.force)
    t0 = time.perf_counter()
    run, m = run_stabilize(args.recovered, args.out, cfg, parse_frames(args.frames), args.checkpoint,
                           preset=str(args.preset))
    b, a = m["l1_to_neutral_before"], m["l1_to_neutral_after"]
    print(f"|T - N| mean over frames: before {sum(b) / len(b):.4f}, after {sum(a) / len(a):.4f}")
    print(f"wrote {run.path} ({len(m['frames'])} frames, {time.perf_counter() - t0:.1f} s)")
    return 0


def register(groups) -> None:
    rc = groups["recover"]
    p = rc.add_parser("geometry", help="machine-vision MVS -> fitted template meshes, head poses, geometry maps",
                      description="Reads the capture's calibration.yml, schedule.json, dome.toml, manifest.json's frame "
                                  "list (optional) and the 'rgb' layer of frames/fNNNN/mv/<camera>.exr, and the "
                                  "face template (--template). Nothing else (docs/RECOVERY_LAYOUT.md).")
    p.add_argument("capture", help="capture folder (docs/CAPTURE_LAYOUT.md)")
    add_out(p, "output folder")
    p.add_argument("--preset", default=GEOMETRY_PRESET, help=f"eval/ preset or .toml (default {GEOMETRY_PRESET})")
    p.add_argument("--template", default=None, help="face template to fit: ICT-FaceKit folder, 'builtin' or a head mesh "
                                                    "(default: the preset's model, else the default ICT folder)")
    add_frames(p)
    add_set(p)
    p.set_defaults(func=_geometry)

    s = rc.add_parser("stabilize", help="texture stabilization network Phi (Sec. 4.2): train or load, then warp every frame",
                      description="Reads frames/fNNNN/maps.exr (albedo, specular, normal_tangent, weight) of a "
                                  "'recover photometric' run (and --checkpoint). Nothing else.")
    s.add_argument("recovered", help="output folder of 'diffcap recover photometric'")
    add_out(s, "output folder")
    s.add_argument("--preset", default=STABILIZE_PRESET, help=f"eval/ preset or .toml (default {STABILIZE_PRESET})")
    s.add_argument("--checkpoint", default=None, help="load Phi from this phi.pt instead of training")
    add_frames(s)
    add_set(s)
    s.set_defaults(func=_stabilize)
