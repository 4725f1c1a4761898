"""``diffcap train PRESET --data DIR --out DIR [--stage 1|2|3|all] [--resume | --extend] [--set k=v]`` and
``diffcap infer CHECKPOINT IMAGES --out DIR``."""
from __future__ import annotations

import os


def _cmd_train(args) -> int:
    from ..core.errors import InputError
    from ..core.runfolder import prepare_out
    from .train import extend_run, load_config, train

    cfg = load_config(args.preset, args.set or ())
    if (args.resume or args.extend) and args.force:
        raise InputError(f"--{'extend' if args.extend else 'resume'} and --force: --force removes the checkpoint it "
                         "continues from; give one")
    main_rank = os.environ.get("RANK", "0") == "0"  # under torchrun rank 0 alone writes --out (asset.distributed)
    if main_rank:
        prepare_out(args.out, "asset.train", args.force)
        if args.extend:
            if args.stage not in ("3", "all"):
                raise InputError(f"--extend lengthens stage 3: --stage {args.stage} would train none of it")
            extend_run(cfg, args.out, args.data)
    m = train(cfg, args.data, args.out, stage=args.stage, resume=args.resume or args.extend)
    if main_rank:
        block = "test" if "test" in m else "val"
        print(f"{block}: " + " ".join(f"{k}={v:.5g}" for k, v in m[block].items()))
    return 0


def _cmd_infer(args) -> int:
    from ..core.runfolder import prepare_out
    from .infer import infer_folder

    prepare_out(args.out, "asset.infer", args.force)
    names = infer_folder(args.checkpoint, args.images, args.out, device=args.device)
    print(f"{len(names)} frame(s) -> {args.out}")
    return 0


def register(groups) -> None:
    from ..core.cliargs import add_out

    top = groups["_top"]
    p = top.add_parser("train", help="train the neural facial asset (Sec. 5) on a training set")
    p.add_argument("preset", help="train/ preset name or .toml path (tiny, default, paper)")
    p.add_argument("--data", required=True, help="training set folder (docs/TRAINING_SET.md)")
    add_out(p, "run folder (checkpoints, CSV logs, plots, previews)")
    p.add_argument("--stage", default="all", choices=["1", "2", "3", "all"], help="train up to the end of this stage")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt (bit-for-bit)")
    p.add_argument("--extend", action="store_true",
                   help="continue the run in OUT with a longer stage 3 (raise schedule.stage3_steps with --set; "
                        "nothing else may differ): the steps of one run of the longer schedule")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a preset value, e.g. schedule.stage1_steps=50")
    p.set_defaults(func=_cmd_train)
    q = top.add_parser("infer", help="face crops -> geometry + 4K textures with a trained asset (Eq. 19)")
    q.add_argument("checkpoint", help="best.pt / last.pt of a training run")
    q.add_argument("images", help="an EXR crop, a folder of EXR crops, or a training-set folder")
    add_out(q, "output folder")
    q.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    q.set_defaults(func=_cmd_infer)
