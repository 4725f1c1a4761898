"""``diffcap recover photometric CAPTURE --out DIR``; :func:`register` also adds the geometry and
stabilization commands of :mod:`diffcap.recover.cli_geometry`."""
from __future__ import annotations

import time
from pathlib import Path

from ..core.cliargs import add_frames, add_out, add_set, parse_frames
from ..core.config import from_dict, resolve_preset
from ..core.raytasks import add_ray

DEFAULT_PRESET = "photometric_head"


def load_eval_preset(preset: str, overrides=()):
    """(PhotometricConfig, the preset's ``[validate]`` table as a dict) of an ``eval/`` preset plus
    ``key=value`` overrides; the ``[validate]`` table is read by :mod:`diffcap.validation`."""
    from .photometric.pipeline import PhotometricConfig

    data = resolve_preset(preset, "eval", overrides)
    vdata = data.pop("validate", {})
    where = f"eval/{Path(str(preset)).stem}"
    return from_dict(PhotometricConfig, data, where=where), vdata


def geometry_arg(capture, geometry: str):
    """``--geometry``: a folder, or ``truth`` -> the performer's meshes (the one place recovery may
    open the truth, by name; the run's manifest then says so first)."""
    if geometry == "truth":
        from ..capture.truth import TruthGeometry

        return TruthGeometry(capture)
    return geometry


def _photometric(args) -> int:
    from .photometric.pipeline import run_photometric

    from ..core.runfolder import prepare_out

    cfg, _ = load_eval_preset(args.preset, args.set)
    prepare_out(args.out, "recover.photometric", args.force)
    if cfg.recovery.shadowing:  # shadow rays against the geometry (recover/photometric/visibility.py)
        from ..core import mitsuba_env

        mitsuba_env.init("rgb")
    t0 = time.perf_counter()
    geometry = geometry_arg(args.capture, args.geometry)
    run = run_photometric(args.capture, args.out, cfg, parse_frames(args.frames), geometry, preset=str(args.preset),
                          template=args.template, ray=args.ray, ray_cpus=args.ray_cpus)
    if geometry is not args.geometry:
        print(f"NOTE: {geometry.label}")
    print(f"wrote {run.path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def register(groups) -> None:
    rc = groups["recover"]
    p = rc.add_parser("photometric", help="polarized gradient illumination -> albedo, specular, normal UV maps per frame",
                      description="Reads the capture's calibration.yml, schedule.json, dome.toml, manifest.json's frame "
                                  "list (optional: else the frames/fNNNN folders) and the 'rgb' layer of "
                                  "frames/fNNNN/hs/<camera>/*.exr; the meshes of --geometry (fNNNN.npz) and the "
                                  "face template its manifest names (or --template) for topology and UVs. Nothing "
                                  "else: not performer.json, the truth layers or gt/ (docs/CAPTURE_LAYOUT.md, "
                                  "docs/RECOVERY_LAYOUT.md).")
    p.add_argument("capture", help="capture folder (diffcap synth capture, or your own in the same layout)")
    add_out(p, "output folder (complete frames are skipped on a rerun)")
    p.add_argument("--preset", default=DEFAULT_PRESET, help=f"eval/ preset or .toml (default {DEFAULT_PRESET})")
    add_frames(p)
    p.add_argument("--geometry", required=True, metavar="DIR|truth",
                   help="output of 'diffcap recover geometry' (fNNNN.npz; or fNNNN.ply in template vertex order); "
                        "'truth': the performer's ground-truth meshes, for validation only (the manifest says so)")
    p.add_argument("--template", default=None, help="face template for topology/UVs: ICT-FaceKit folder, 'builtin' or a head mesh "
                                                    "(default: the one the geometry run fitted)")
    add_ray(p)
    add_set(p)
    p.set_defaults(func=_photometric)

    from . import cli_geometry

    cli_geometry.register(groups)
