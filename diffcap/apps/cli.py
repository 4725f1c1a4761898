"""``diffcap apply video|retarget|edit``: the applications of a trained asset (Sec. 6).

    diffcap apply video CHECKPOINT FOOTAGE --out DIR [--set key=value]
    diffcap apply retarget CHECKPOINT --driver FOOTAGE --out DIR [--data TRAINING_SET] [--set ...]
    diffcap apply edit CHECKPOINT FOOTAGE --out DIR (--character MESH.obj --textures EXR | --character-asset CKPT)

FOOTAGE is a video file (mp4, avi) or an image folder; footage rendered by diffcap carries its
camera (``<video>.calibration.json`` / ``<folder>/calibration.json``), other footage is cropped
with OpenCV's Haar face detector.
"""
from __future__ import annotations

from ..core.cliargs import add_out, add_set
from ..core.runfolder import prepare_out


def _cfg(cls, sets, where):
    from ..core.config import deep_merge, from_dict, parse_override

    data: dict = {}
    for s in sets or ():
        data = deep_merge(data, parse_override(s))
    return from_dict(cls, data, where)


def _init_mitsuba():
    from ..core import mitsuba_env

    mitsuba_env.init("rgb")


def _cmd_video(args) -> int:
    from .video import VideoConfig, apply_video

    cfg = _cfg(VideoConfig, args.set, "apply video")
    prepare_out(args.out, "apps.video", args.force)
    _init_mitsuba()
    r = apply_video(args.checkpoint, args.footage, args.out, cfg, device=args.device)
    j = r.jitter
    print(f"{len(r.vertices)} frame(s) ({r.method} crops) -> {args.out}; rigid-vertex jitter RMS {j.rigid_rms_mm:.4f} mm "
          f"(max {j.rigid_max_mm:.4f} mm, all driven vertices {j.all_rms_mm:.4f} mm)")
    return 0


def _cmd_retarget(args) -> int:
    from pathlib import Path

    from .retarget import RetargetConfig, retarget
    from .video import VideoConfig, apply_video

    cfg = _cfg(RetargetConfig, args.set, "apply retarget")
    prepare_out(args.out, "apps.retarget", args.force)
    _init_mitsuba()
    p = retarget(args.checkpoint, args.driver, args.out, cfg, data=args.data, device=args.device)
    r = apply_video(p, args.driver, Path(args.out) / "driven", VideoConfig(max_frames=cfg.max_frames), device=args.device)
    print(f"retargeted asset {p}; {len(r.vertices)} driven frame(s) -> {Path(args.out) / 'driven'}")
    return 0


def _cmd_edit(args) -> int:
    from ..core.errors import InputError
    from .edit import EditConfig, apply_edit, asset_character, load_character_maps, load_character_mesh, Character
    from .predict import Asset

    cfg = _cfg(EditConfig, args.set, "apply edit")
    prepare_out(args.out, "apps.edit", args.force)
    if args.character_asset:
        char = asset_character(Asset.load(args.character_asset), cfg.roughness)
        src = {"character_asset": args.character_asset}
    elif args.character and args.textures:
        char = Character(load_character_mesh(args.character), load_character_maps(args.textures, cfg.roughness))
        src = {"character": args.character, "textures": args.textures}
    else:
        raise InputError("apply edit needs --character MESH.obj and --textures EXR, or --character-asset CHECKPOINT")
    _init_mitsuba()
    r = apply_edit(args.checkpoint, args.footage, args.out, char, cfg, device=args.device, source=src)
    print(f"{len(r.vertices)} frame(s) driven ({r.path} transfer) -> {args.out}")
    return 0


def register(groups) -> None:
    g = groups["apply"]
    p = g.add_parser("video", help="video-driven asset (Sec. 6.1): footage -> meshes, glTF, 4K textures, preview, render")
    p.add_argument("checkpoint", help="best.pt / last.pt of an asset training run")
    p.add_argument("footage", help="video file (mp4, avi) or image folder")
    add_out(p)
    p.add_argument("--device", default="cpu", help="torch device")
    add_set(p)
    p.set_defaults(func=_cmd_video)
    q = g.add_parser("retarget", help="cross-identity retargeting (Sec. 6.2): fine-tune on a driver's footage")
    q.add_argument("checkpoint", help="the original performer's asset checkpoint")
    q.add_argument("--driver", required=True, help="the driver's footage (video or image folder)")
    q.add_argument("--data", default=None, help="the original training set (default: the one the training run names)")
    add_out(q)
    q.add_argument("--device", default="cpu", help="torch device")
    add_set(q)
    q.set_defaults(func=_cmd_retarget)
    e = g.add_parser("edit", help="editing and wrinkle transfer (Sec. 6.3): drive a character's neutral")
    e.add_argument("checkpoint", help="the driving asset's checkpoint")
    e.add_argument("footage", help="driving footage (video or image folder)")
    e.add_argument("--character", default=None, help="the character's neutral mesh, OBJ with UVs")
    e.add_argument("--textures", default=None, help="the character's neutral textures EXR (albedo, normal, specular[, roughness])")
    e.add_argument("--character-asset", default=None, help="another asset checkpoint as the character (wrinkle transfer)")
    add_out(e)
    e.add_argument("--device", default="cpu", help="torch device")
    add_set(e)
    e.set_defaults(func=_cmd_edit)
