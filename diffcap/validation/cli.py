"""``diffcap validate CAPTURE --out DIR``: recovery errors against the rendered truth (reads the
capture's truth layers and the performer run through :mod:`diffcap.capture.truth`; nothing in the
recovery chain imports this package).

What is measured depends on the options (any combination):

- ``--recovered DIR``: a ``recover photometric`` run (metrics.json, report.md, figures/);
- ``--geometry DIR|truth``: run photometric recovery on that geometry into ``OUT/recovered`` first,
  then measure it (``truth``: the performer's meshes; the report's first line says so);
- ``--geometry-run DIR``: a ``recover geometry`` run (geometry_metrics.json, figures/geometry_error.png);
- ``--stabilized DIR``: a ``recover stabilize`` run, and the photometric run it warped
  (stabilize_metrics.json).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..core.cliargs import add_frames, add_out, add_set, parse_frames
from ..core.config import from_dict
from ..core.errors import InputError
from ..recover.cli import DEFAULT_PRESET, geometry_arg, load_eval_preset


def _photometric(args, out: Path, frames, cfg, vcfg) -> None:
    from ..capture.truth import CaptureTruth
    from ..recover.photometric.pipeline import run_photometric
    from .validate import validate

    rec = args.recovered
    if rec is None:
        if cfg.recovery.shadowing:  # shadow rays against the geometry (recover/photometric/visibility.py)
            from ..core import mitsuba_env

            mitsuba_env.init("rgb")
        rec = out / "recovered"
        run_photometric(CaptureTruth(args.capture), rec, cfg, frames, geometry_arg(args.capture, args.geometry),
                        preset=str(args.preset), template=args.template)
    t0 = time.perf_counter()
    m = validate(args.capture, rec, out, cfg, vcfg, frames, run_sweeps=not args.no_sweeps)
    print(f"geometry: {m['geometry']}")
    for f, fm in m["frames"].items():
        for c, e in fm["cameras"].items():
            print(f"frame {f} {c}: diffuse normal (G) {e['diffuse_normal_g_deg']['mean']:.2f} deg, output normal "
                  f"{e['normal_deg']['mean']:.2f} deg, specular normal "
                  f"{e['specular_normal_deg']['mean']:.2f} deg, albedo |rel| G {e['albedo_rel']['G']['mean']:.3f}")
        print(f"frame {f} merged: tangent normal {fm['merged']['normal_tangent_deg']['mean']:.2f} deg, "
              f"albedo |rel| G {fm['merged']['albedo_rel']['G']['mean']:.3f}")
    print(f"wrote {out / 'report.md'} ({time.perf_counter() - t0:.1f} s)")


def _geometry(args, out: Path) -> None:
    from ..core.runfolder import RunFolder
    from .geometry import validate_geometry

    run = RunFolder(out / "geometry", "validate.geometry", {"geometry_run": str(Path(args.geometry_run).resolve())},
                    extra={"capture": str(Path(args.capture).resolve())})
    m = validate_geometry(args.capture, args.geometry_run, out / "geometry")
    run.finish()
    for r, p in zip(m["vertex_error"], m["pose_error"]):
        print(f"frame {r['frame']}: face-region vertex error mean {r['mean_mm']:.2f} mm, p95 {r['p95_mm']:.2f} mm; "
              f"pose error {p['rot_err_deg']:.3f} deg, {p['trans_err_mm']:.2f} mm")
    print(f"wrote {out / 'geometry' / 'geometry_metrics.json'}")


def _stabilized(args, out: Path) -> None:
    from ..core.runfolder import RunFolder
    from .stabilize import validate_stabilized

    run = RunFolder(out / "stabilize", "validate.stabilize", {"stabilized": str(Path(args.stabilized).resolve())},
                    extra={"capture": str(Path(args.capture).resolve())})
    m = validate_stabilized(args.capture, args.stabilized, out / "stabilize")
    run.finish()
    for r in m["frames"]:
        b, a = r["input"], r["stabilized"]
        print(f"frame {r['frame']}: vs truth, input -> stabilized: tangent normal {b['normal_tangent_deg']:.2f} -> "
              f"{a['normal_tangent_deg']:.2f} deg, albedo |rel| G {b['albedo_rel_G']:.3f} -> {a['albedo_rel_G']:.3f}")
    print(f"wrote {out / 'stabilize' / 'stabilize_metrics.json'}")


def _validate(args) -> int:
    if args.recovered is None and args.geometry is None and args.geometry_run is None and args.stabilized is None:
        raise InputError("nothing to validate: give --recovered DIR, --geometry DIR|truth (recover, then measure), "
                         "--geometry-run DIR and/or --stabilized DIR")
    if args.recovered is not None and args.geometry is not None:
        raise InputError("--recovered measures an existing run; --geometry runs a new one: give one of them")
    from ..core.config import to_dict
    from ..core.runfolder import RunFolder, prepare_out
    from .validate import ValidateConfig

    out = Path(args.out)
    frames = parse_frames(args.frames)
    cfg, vdata = load_eval_preset(args.preset, args.set)
    vcfg = from_dict(ValidateConfig, vdata, where=f"eval/{Path(str(args.preset)).stem}.validate")
    prepare_out(out, "validate", args.force)
    measured = {k: str(Path(v).resolve()) if k != "geometry" or v != "truth" else v
                for k, v in (("recovered", args.recovered), ("geometry", args.geometry), ("template", args.template),
                             ("geometry_run", args.geometry_run), ("stabilized", args.stabilized)) if v is not None}
    photometric = args.recovered is not None or args.geometry is not None
    config = {"measured": measured, **({"photometric": to_dict(cfg), "validate": to_dict(vcfg)} if photometric else {})}
    if frames is not None:
        config["frames"] = frames
    # OUT is one validation run folder; recovered/, geometry/ and stabilize/ inside it are run folders too
    run = RunFolder(out, "validate", config, extra={"capture": str(Path(args.capture).resolve()),
                                                    "preset": str(args.preset)})
    if args.geometry_run is not None:
        _geometry(args, out)
    if args.stabilized is not None:
        _stabilized(args, out)
    if photometric:
        _photometric(args, out, frames, cfg, vcfg)
    run.finish()
    return 0


def register(groups) -> None:
    v = groups["_top"].add_parser("validate", help="recovery errors vs rendered truth: metrics JSON + report with figures",
                                  description="\n\n".join(__doc__.split("\n\n")[1:]).strip(),
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
    v.add_argument("capture", help="capture folder (with its rendered truth: gt/, truth layers, performer.json)")
    v.add_argument("--recovered", default=None, help="output of 'recover photometric' to measure")
    v.add_argument("--geometry", default=None, metavar="DIR|truth",
                   help="run photometric recovery on this geometry into OUT/recovered, then measure it")
    v.add_argument("--template", default=None, help="face template for --geometry DIR (as in 'recover photometric')")
    v.add_argument("--geometry-run", default=None, help="output of 'recover geometry' to measure against the truth")
    v.add_argument("--stabilized", default=None, help="output of 'recover stabilize' to measure (with its input)")
    add_out(v, "output folder")
    v.add_argument("--preset", default=DEFAULT_PRESET, help=f"eval/ preset or .toml (default {DEFAULT_PRESET})")
    add_frames(v)
    v.add_argument("--no-sweeps", action="store_true",
                   help="skip the sweeps (synthetic spheres; the reference renders of the inter-reflection effect)")
    add_set(v)
    v.set_defaults(func=_validate)
