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
becomes one line on stderr and exit code 2, as does an OSError (a disk full, a folder that cannot
be written); argparse's usage errors exit 2 too.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .core.errors import DiffcapError

DESCRIPTION = ("A simulated FaStage light stage and the capture-to-neural-asset pipeline of Zhang et al. 2022 "
               "(Video-driven Neural Physically-based Facial Asset for Production). Commands mirror the stages; "
               "each writes a run folder (config.toml, manifest.json, outputs, previews).")
EPILOG = ("stages in data-flow order: stage show -> synth performer -> synth capture -> recover geometry -> "
          "recover photometric -> validate -> recover stabilize -> dataset build -> train -> infer; "
          "'diffcap demo' runs them all on a small example. --frames is always a range A:B (B exclusive; "
          ":B is the first B frames). Bad input: one line on stderr, exit code 2.")

GROUPS = {
    "stage": "the FaStage dome as data",
    "synth": "synthetic performers and rendered captures",
    "recover": "capture math: photometric maps, geometry, texture stabilization",
    "dataset": "the neural asset's training set",
    "apply": "applications of a trained asset: video-driven, retargeting, editing",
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
    "diffcap.apps.cli",
    "diffcap.demo",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffcap", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"diffcap {__version__}")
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
    _describe_commands(parser)
    return parser


def _describe_commands(parser: argparse.ArgumentParser) -> None:
    """Give every sub-command's own ``--help`` its one-line summary as description."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                sub = action.choices[choice.dest]
                if sub.description is None and choice.help:
                    sub.description = choice.help[0].upper() + choice.help[1:] + "."
                _describe_commands(sub)


def main(argv=None) -> int:
    from .core import runfolder

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (2)
        return int(exc.code or 0)
    outer, runfolder.COMMAND = runfolder.COMMAND, ["diffcap", *argv]  # what the manifests record
    try:
        rc = args.func(args)
    except DiffcapError as exc:
        print(f"diffcap: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"diffcap: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("diffcap: interrupted", file=sys.stderr)
        return 130
    finally:
        runfolder.COMMAND = outer
        runfolder.forget_forced()  # a --force that never reached its RunFolder must not outlive the command
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
