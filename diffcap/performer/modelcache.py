"""The face-model cache: parsed models as one ``.npz`` each under ``$DIFFCAP_CACHE`` (else
``~/.cache/diffcap``), keyed by a checksum of the input files (:func:`input_key`).

Every loader (ICT folder, built-in head, user mesh) builds a dict of arrays in the layout
:func:`diffcap.performer.facemodel.FaceModel` is made from; a damaged cache file is rebuilt.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ..core.atomic import atomic_path


def cache_dir() -> Path:
    """``$DIFFCAP_CACHE`` or ``~/.cache/diffcap``."""
    return Path(os.environ.get("DIFFCAP_CACHE") or Path.home() / ".cache" / "diffcap")


def input_key(folder: Path, stems: list[str], tag: str) -> str:
    """Cache key: ``tag`` (loader name + version) + per file (name, size, mtime_ns, SHA-256 of
    its first and last 64 KiB); ``stems`` are file names relative to ``folder``."""
    h = hashlib.sha256(tag.encode())
    for stem in sorted(stems):
        p = Path(folder) / stem
        st = p.stat()
        h.update(f"{stem}:{st.st_size}:{st.st_mtime_ns}:".encode())
        with open(p, "rb") as f:
            h.update(f.read(65536))
            if st.st_size > 65536:
                f.seek(max(65536, st.st_size - 65536))
                h.update(f.read(65536))
    return h.hexdigest()[:24]


def read_cached(name: str) -> dict | None:
    """The arrays of cache file ``name`` (e.g. ``"ict_<key>.npz"``), or None when absent or damaged."""
    cfile = cache_dir() / name
    if not cfile.is_file():
        return None
    try:
        with np.load(cfile, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError):
        return None  # a damaged cache is rebuilt by the caller


def write_cached(name: str, arrays: dict) -> None:
    """Store ``arrays`` as cache file ``name`` (atomically: a reader never sees half a file)."""
    cfile = cache_dir() / name
    cfile.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(cfile) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
