"""Checkpoints: ``torch.save`` of tensors and plain data, loaded with ``weights_only=True``.

A diffcap checkpoint is a dict of tensors, numbers, strings, lists and dicts (no numpy arrays, no
Python objects), so :func:`load_checkpoint` never unpickles code: a file that names any other
Python object (a checkpoint from elsewhere, or a tampered one) is refused with an InputError.
torch is imported only when a checkpoint is read or written.
"""
from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

from .atomic import atomic_path
from .errors import InputError


def save_checkpoint(path: str | os.PathLike, data: dict[str, Any]) -> Path:
    """Atomically ``torch.save`` ``data`` (tensors and plain data only) to ``path``."""
    import torch

    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(data, tmp)
    return path


def _refusal(exc: BaseException) -> str:
    """``GLOBAL posix.system`` (the object a refused file names), else the error's last line."""
    import re

    m = re.search(r"GLOBAL\s+([\w.]+)", str(exc))
    if m:
        return f"GLOBAL {m.group(1).rstrip('.')}"
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return (lines[-1] if lines else type(exc).__name__).rstrip(".")


def load_checkpoint(path: str | os.PathLike, map_location: str = "cpu", what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)``; a missing, unreadable or unsafe file raises InputError."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {what} not found")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "global" not in str(exc).lower():  # not a pickle at all, or a damaged one
            raise InputError(f"{path}: unreadable {what} ({_refusal(exc)})") from None
        raise InputError(f"{path}: refused to load: it holds Python objects other than tensors and plain data "
                         f"({_refusal(exc)}); not a diffcap {what}") from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, zipfile/pickle errors on corrupt files
        msg = str(exc).splitlines()[0] if str(exc) else ""
        raise InputError(f"{path}: unreadable {what} ({type(exc).__name__}: {msg})") from None
