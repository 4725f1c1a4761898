"""``diffcap validate CAPTURE --out DIR``: recovery error against the rendered truth (reads the
capture's truth layers and the performer run; nothing in the recovery chain imports this package)."""
from __future__ import annotations

import time
from pathlib import Path

from ..core.cliargs import add_frames, add_set, parse_frames
from ..core.config import from_dict
from ..recover.cli import DEFAULT_PRESET, load_eval_preset


def _validate(args) -> int:
    from ..core.config import to_dict
    from ..core.runfolder import RunFolder
    from ..recover.photometric.pipeline import run_photometric
    from .validate import ValidateConfig, validate

    cfg, vdata = load_eval_preset(args.preset, args.set)
    vcfg = from_dict(ValidateConfig, vdata, where=f"eval/{Path(str(args.preset)).stem}.validate")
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

