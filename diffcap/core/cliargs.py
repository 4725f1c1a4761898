"""Argument helpers shared by the stage CLIs (frame ranges, ``--out``/``--force``, ``--set`` overrides).

``--frames`` has one meaning in every command: a half-open range ``A:B`` of frame indices
(frames A, A+1, ..., B-1); ``:B`` is short for ``0:B``, the first B frames. A bare number is
refused with a hint (it used to mean a count in some commands and one frame in others).
"""
from __future__ import annotations

from .errors import InputError

FRAMES_HELP = "frame range A:B (B exclusive); :B is the first B frames"


def parse_frames(text: str | None) -> list[int] | None:
    """``"A:B"`` -> [A, ..., B-1]; ``":B"`` -> [0, ..., B-1]; None -> None (all frames)."""
    if text is None:
        return None
    text = str(text).strip()
    if ":" not in text:
        try:
            n = int(text)
        except ValueError:
            n = None
        hint = ("" if n is None or n < 0 else "; frame 0 alone is --frames 0:1 (a count of frames is >= 1)" if n == 0
                else f"; the first {n} frames are --frames :{n}, frame {n} alone is --frames {n}:{n + 1}")
        raise InputError(f"--frames {text!r}: expected a range A:B (B exclusive){hint}")
    a, b = text.split(":", 1)
    try:
        start, stop = int(a) if a.strip() else 0, int(b)
    except ValueError:
        raise InputError(f"--frames {text!r}: expected a range A:B of frame indices (B exclusive), e.g. 0:6") from None
    if start < 0:
        raise InputError(f"--frames {text!r}: frame indices start at 0")
    if stop <= start:
        raise InputError(f"--frames {text!r}: empty range (B must be greater than A)")
    return list(range(start, stop))


def parse_frame_count(text: str | None, command: str) -> int | None:
    """For commands that make or take frames from the start (``synth performer``, ``dataset build
    --performer``): ``":N"`` / ``"0:N"`` -> N; None -> None."""
    frames = parse_frames(text)
    if frames is None:
        return None
    if frames[0] != 0:
        raise InputError(f"--frames {text!r}: {command} takes frames from 0; give --frames :{frames[-1] + 1}")
    return len(frames)


def add_frames(parser, help_default: str = "all") -> None:
    """Add ``--frames A:B``."""
    parser.add_argument("--frames", default=None, metavar="A:B", help=f"{FRAMES_HELP}; default {help_default}")


def add_out(parser, help: str = "run folder to write") -> None:
    """Add ``--out DIR`` (required) and ``--force`` (replace a run folder that holds another run)."""
    parser.add_argument("--out", required=True, help=f"{help} (a rerun with the same settings resumes into it)")
    parser.add_argument("--force", action="store_true",
                        help="replace what --out holds: its old contents are removed first")


def add_set(parser) -> None:
    """Add the repeatable ``--set KEY=VALUE`` preset override."""
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a preset value (repeatable)")
