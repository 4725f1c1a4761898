"""``diffcap dataset build``: from a performer's ground truth (``--performer RUN``) or from recovered
data (``--recovered GEOMETRY STABILIZED --capture CAPTURE``; ``--set`` sets RecoveredBuildConfig fields)."""
from __future__ import annotations

import numpy as np

from ..core.cliargs import add_frames, add_out, add_set, parse_frame_count, parse_frames


def _cmd_build(args) -> int:
    from ..core import mitsuba_env
    from ..core.config import from_dict, to_dict
    from ..core.errors import InputError
    from ..core.runfolder import RunFolder, prepare_out
    from .from_truth import BuildConfig, build_from_truth, open_performer

    if args.recovered:
        return _build_recovered(args)
    if args.performer is None:
        raise InputError("dataset build: give --performer RUN (ground truth) or --recovered GEOMETRY STABILIZED --capture CAPTURE")
    if args.capture:
        raise InputError("--capture with --performer: the ground-truth switch renders its own crops; "
                         "use --recovered GEOMETRY STABILIZED --capture CAPTURE for a capture's images")
    n = parse_frame_count(args.frames, "dataset build --performer") or 0
    cfg = from_dict(BuildConfig, {"max_frames": n, "spp": args.spp}, "dataset.build")
    prepare_out(args.out, "dataset.build", args.force)
    mitsuba_env.init("rgb")
    run = open_performer(args.performer, frames=n, seed=args.seed)
    rf = RunFolder(args.out, "dataset.build", to_dict(cfg), seed=args.seed,
                   extra={"performer": str(args.performer)})
    index = build_from_truth(run, args.out, cfg, seed=args.seed)
    _previews(args.out)
    rf.finish()
    print(index)
    return 0


def _build_recovered(args) -> int:
    """The recovered path: geometry + stabilized textures + the capture's machine-vision crops."""
    from ..core.config import deep_merge, from_dict, parse_override, to_dict
    from ..core.errors import InputError
    from ..core.runfolder import RunFolder, prepare_out
    from .from_recovered import RecoveredBuildConfig, build_from_recovered

    if not args.capture:
        raise InputError("--recovered needs --capture CAPTURE (the machine-vision images for the crops)")
    geometry, stabilized = args.recovered
    data = {}
    for o in args.set or ():
        data = deep_merge(data, parse_override(o))
    cfg = from_dict(RecoveredBuildConfig, data, "dataset.build --recovered")
    frames = parse_frames(args.frames)
    prepare_out(args.out, "dataset.build", args.force)
    recorded = to_dict(cfg) if frames is None else {**to_dict(cfg), "frames": frames}  # what was done
    rf = RunFolder(args.out, "dataset.build", recorded, seed=args.seed,
                   extra={"source": "recovered", "geometry": geometry, "stabilized": stabilized, "capture": args.capture})
    index = build_from_recovered(geometry, stabilized, args.capture, args.out, cfg, frames=frames)
    _previews(args.out)
    rf.finish()
    print(index)
    return 0


def _previews(out) -> None:
    from pathlib import Path

    from ..core import preview
    from .layout import TrainingSet

    ts = TrainingSet.open(out)
    ids = [f.id for f in ts.frames][:: max(1, len(ts.frames) // 6)][:6]
    crops = [ts.crop(f, v) for f in ids for v in ts.views]
    # one exposure for every tile (comparable), chosen on the face: its 99th percentile maps to 0.9
    face = [c[0][c[1] > 0.5] for c in crops]
    face = np.concatenate(face) if any(x.size for x in face) else np.zeros((0, 3), np.float32)
    exposure = preview.auto_exposure(face[None]) if face.size else 1.0
    tiles = [preview.linear_to_srgb8(rgb, exposure) for rgb, _ in crops]
    preview.write_png(Path(out) / "previews" / "crops.png", preview.titled_grid(
        tiles, len(ts.views), [f"view {v}" for v in ts.views], [f"frame {f}" for f in ids],
        f"training-set crops (linear RGB x {exposure:.3g}, sRGB; one exposure for every tile)"))
    tex = [preview.linear_to_srgb8(np.clip(ts.textures(f)[..., :3], 0, 1)) for f in ids]
    preview.write_png(Path(out) / "previews" / "albedo.png", preview.titled_grid(
        tex, len(tex), [f"frame {f}" for f in ids], [""], "training-set albedo maps (UV, sRGB)"))



def register(groups) -> None:
    p = groups["dataset"].add_parser("build", help="the neural asset's training set, from ground truth or recovered data")
    p.add_argument("--performer", default=None, help="ground-truth switch: performer run folder (diffcap synth performer), or 'toy'")
    p.add_argument("--recovered", nargs=2, metavar=("GEOMETRY", "STABILIZED"), default=None,
                   help="recovered path: outputs of 'recover geometry' and 'recover stabilize' (needs --capture)")
    add_out(p, "training set folder to write")
    p.add_argument("--capture", default=None, help="capture dataset whose machine-vision images give the crops (with --recovered)")
    add_frames(p, "all (toy performer: --frames :N makes N frames; --performer takes the first N)")
    p.add_argument("--spp", type=int, default=32, help="samples per pixel of the crop renders")
    p.add_argument("--seed", type=int, default=0, help="seed of the renders (and the toy performer)")
    add_set(p)
    p.set_defaults(func=_cmd_build)
