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


_DIGESTS: dict[tuple, str] = {}
"""per process: (path, inode, size, mtime_ns, ctime_ns) -> SHA-256 of the file's bytes (a file is hashed
once while unchanged; a replaced or edited file changes its inode or ctime, which no copy tool sets)"""


def _digest(p: Path, st) -> str:
    memo = (str(p.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if memo not in _DIGESTS:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _DIGESTS[memo] = h.hexdigest()
    return _DIGESTS[memo]


def input_key(folder: Path, stems: list[str], tag: str, legacy: bool = False) -> str:
    """Cache key: ``tag`` (loader name + version) + per file its name, size and the SHA-256 of its
    bytes (``stems``: file names relative to ``folder``). The files' times and places do not enter:
    a model copied to another folder or machine has the same key.

    ``legacy``: the key runs written before this rule carry, which also hashed each file's mtime
    and only its first and last 64 KiB (a copy of the same files had another key); kept only so
    that :class:`diffcap.performer.run.PerformerRun` still opens those runs where their files are."""
    h = hashlib.sha256(tag.encode() if legacy else f"{tag}/content".encode())
    for stem in sorted(stems):
        p = Path(folder) / stem
        st = p.stat()
        if not legacy:
            h.update(f"{stem}:{st.st_size}:{_digest(p, st)}:".encode())
            continue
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
