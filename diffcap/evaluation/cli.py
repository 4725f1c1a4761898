"""``diffcap eval PROTOCOL --out DIR [--set key=value]``: run an evaluation protocol (eval/README.md)."""
from __future__ import annotations


def _cmd_eval(args) -> int:
    from ..core.runfolder import prepare_out
    from .protocol import load_protocol
    from .run import run_protocol

    cfg = load_protocol(args.protocol, args.set or ())
    prepare_out(args.out, "evaluation", args.force)
    res = run_protocol(cfg, args.out)
    t2 = " ".join(f"{m}={v['geo_rmse']:.5g}" for m, v in res["table2"].items())
    print(f"Table 2 geometry RMSE (normalised): {t2}")
    print(f"report: {args.out}/report.md")
    return 0


def register(groups) -> None:
    from ..core.cliargs import add_out

    p = groups["_top"].add_parser("eval", help="evaluation protocol: Table 2, baselines, ablations, relit comparisons")
    p.add_argument("protocol", help="eval/ protocol name (tiny, default) or a .toml path")
    add_out(p, "run folder (resumes when it holds the same protocol)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a protocol value, e.g. relight.spp=16")
    p.set_defaults(func=_cmd_eval)
