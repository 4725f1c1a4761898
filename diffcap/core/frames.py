"""Frame folder names: the one convention every run folder uses.

A frame ``f`` (an int >= 0) lives in ``ROOT/frames/fNNNN`` (``f`` zero-padded to at least four
digits: ``frames/f0012``; frame 12345 is ``frames/f12345``). The performer run, the capture,
every ``recover`` run and the training set name their frames this way, and only through these
functions (docs/CAPTURE_LAYOUT.md, docs/PERFORMER_LAYOUT.md, docs/TRAINING_SET.md).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

FRAMES = "frames"
_NAME = re.compile(r"^f(\d{4,})$")


def frame_name(f: int) -> str:
    """``fNNNN``: the folder name of frame ``f``."""
    f = int(f)
    if f < 0:
        raise ValueError(f"frame {f}: frame numbers are >= 0")
    return f"f{f:04d}"


def frame_rel(f: int) -> str:
    """``frames/fNNNN``: frame ``f``'s folder relative to its run folder (POSIX separators)."""
    return f"{FRAMES}/{frame_name(f)}"


def frame_dir(root: str | os.PathLike, f: int) -> Path:
    """``ROOT/frames/fNNNN``."""
    return Path(root) / FRAMES / frame_name(f)


def parse_frame_name(name: str) -> int | None:
    """The frame number of a folder name ``fNNNN``, or None if ``name`` is not one."""
    m = _NAME.match(name)
    return int(m.group(1)) if m else None


def list_frames(root: str | os.PathLike, needs: str | None = None) -> list[int]:
    """Sorted frame numbers of ``ROOT/frames/fNNNN`` folders (those holding the file ``needs``, if given)."""
    d = Path(root) / FRAMES
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        f = parse_frame_name(p.name)
        if f is not None and p.is_dir() and (needs is None or (p / needs).is_file()):
            out.append(f)
    return sorted(out)
