"""The ``diffcap`` command line. Commands mirror the stages:

    diffcap doctor
    diffcap stage describe|show PRESET
    diffcap synth performer|capture|check ...
    diffcap recover photometric|geometry|stabilize ...
    diffcap validate CAPTURE ...
    diffcap dataset build ...
    diffcap train|infer ...
    diffcap eval PROTOCOL --out DIR
    diffcap demo

Each stage's ``cli`` module has ``register(groups)`` that adds its sub-commands to the groups
(argparse sub-parsers) it owns; a handler returns an exit code. A :class:`DiffcapError`
becomes one line on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .core.errors import DiffcapError

GROUPS = {
    "stage": "the FaStage dome as data",
    "synth": "synthetic performers and rendered captures",
    "recover": "capture math: photometric maps, geometry, texture stabilization",
    "dataset": "the neural asset's training set",
}
# Modules that register commands; a stage not yet present is skipped.
COMMAND_MODULES = [
    "diffcap.core.doctor",
    "diffcap.stage.cli",
    "diffcap.performer.cli",
    "diffcap.capture.cli",
    "diffcap.recover.cli",
    "diffcap.validation.cli",
    "diffcap.dataset.cli",
    "diffcap.asset.cli",
    "diffcap.evaluation.cli",
    "diffcap.demo",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffcap", description=__doc__.split("\n\n")[0])
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    top.required = True
    groups = {"_top": top}
    for name, helptext in GROUPS.items():
        p = top.add_parser(name, help=helptext)
        sub = p.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
        sub.required = True
        groups[name] = sub
    for modname in COMMAND_MODULES:
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name and (exc.name == modname or modname.startswith(exc.name + ".")):
                continue
            raise
        mod.register(groups)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except DiffcapError as exc:
        print(f"diffcap: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("diffcap: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
