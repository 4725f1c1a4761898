"""Argument helpers shared by the stage CLIs (frame ranges, ``--set`` overrides)."""
from __future__ import annotations

from .errors import InputError


def parse_frames(text: str | None) -> list[int] | None:
    """``"A:B"`` -> [A, ..., B-1]; ``"A"`` -> [A]; None -> None (all frames)."""
    if text is None:
        return None
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            r = range(int(a or 0), int(b))
        else:
            r = range(int(text), int(text) + 1)
    except ValueError:
        raise InputError(f"--frames {text!r}: expected A:B (frame indices, B exclusive) or A") from None
    if len(r) == 0:
        raise InputError(f"--frames {text!r}: empty range")
    return list(r)


def add_frames(parser, help_default: str = "all") -> None:
    """Add ``--frames A:B``."""
    parser.add_argument("--frames", default=None, help=f"A:B frame range (B exclusive); default {help_default}")


def add_set(parser) -> None:
    """Add the repeatable ``--set KEY=VALUE`` preset override."""
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a preset value (repeatable)")
