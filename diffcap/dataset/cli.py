"""``diffcap dataset build --performer RUN --out DIR [--capture CAPTURE]`` (the ground-truth switch)."""
from __future__ import annotations

import numpy as np


def _cmd_build(args) -> int:
    from ..core import mitsuba_env
    from ..core.config import from_dict, to_dict
    from ..core.errors import InputError
    from ..core.runfolder import RunFolder
    from .from_truth import BuildConfig, build_from_truth, open_performer

    if args.capture:
        raise InputError("--capture: building crops from a capture dataset is not implemented yet; "
                         "omit it to render the crops from the performer's ground truth")
    cfg = from_dict(BuildConfig, {"max_frames": args.frames or 0, "spp": args.spp}, "dataset.build")
    mitsuba_env.init("rgb")
    run = open_performer(args.performer, frames=args.frames or 0, seed=args.seed)
    rf = RunFolder(args.out, "dataset.build", to_dict(cfg), seed=args.seed,
                   extra={"performer": str(args.performer)})
    index = build_from_truth(run, args.out, cfg, seed=args.seed)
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
    tiles = [preview.linear_to_srgb8(ts.crop(f, v)[0], 2.0) for f in ids for v in ts.views]
    preview.write_png(Path(out) / "previews" / "crops.png", preview.contact_sheet(tiles, len(ts.views)))
    tex = [preview.linear_to_srgb8(np.clip(ts.textures(f)[..., :3], 0, 1)) for f in ids]
    preview.write_png(Path(out) / "previews" / "albedo.png", preview.contact_sheet(tex, len(tex)))



def register(groups) -> None:
    p = groups["dataset"].add_parser("build", help="training set from a performer run's ground truth (crops rendered)")
    p.add_argument("--performer", required=True, help="performer run folder (diffcap synth performer), or 'toy'")
    p.add_argument("--out", required=True, help="training set folder to write")
    p.add_argument("--capture", default=None, help="capture dataset for the crops (not implemented yet)")
    p.add_argument("--frames", type=int, default=0, help="use only the first N frames (toy: how many to make)")
    p.add_argument("--spp", type=int, default=32, help="samples per pixel of the crop renders")
    p.add_argument("--seed", type=int, default=0, help="seed of the renders (and the toy performer)")
    p.set_defaults(func=_cmd_build)
