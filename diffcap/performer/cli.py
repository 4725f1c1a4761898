"""``diffcap synth performer PRESET --out DIR [--frames :N] [--seed S] [--csv FILE] [--model PATH]``."""
from __future__ import annotations


def _cmd_performer(args) -> int:
    from ..core.cliargs import parse_frame_count
    from ..core.runfolder import prepare_out
    from .config import load_performer_config
    from .synth import synth_performer

    cfg = load_performer_config(args.preset, args.set, parse_frame_count(args.frames, "synth performer"))
    prepare_out(args.out, "synth.performer", args.force)
    out = synth_performer(cfg, args.out, args.seed, csv=args.csv, model_path=args.model,
                          preset_name=str(args.preset))
    print(out)
    return 0


def register(groups) -> None:
    from ..core.cliargs import add_out

    p = groups["synth"].add_parser("performer", help="a synthetic performer: face model, performance, ground-truth textures")
    p.add_argument("preset", help="synth/ preset name or .toml path (e.g. performer_tiny)")
    add_out(p)
    p.add_argument("--frames", default=None, metavar=":N",
                   help="make the first N frames (the script is fitted to them, see the preset's fit)")
    p.add_argument("--seed", type=int, default=0, help="seed for identity, script and textures")
    p.add_argument("--csv", default=None, help="Live Link Face ARKit CSV to perform instead of the script")
    p.add_argument("--model", default=None, help="ICT FaceXModel folder, 'builtin', or your own head: an .obj/.ply/.glb/.gltf file in metres, "
                   "cm or mm, +y up, face towards +z (README 'Your own head'; default: preset / $DIFFCAP_ICT_PATH)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a preset value, e.g. textures.size=512")
    p.set_defaults(func=_cmd_performer)
