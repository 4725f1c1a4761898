"""Run folders: every stage writes ``config.toml`` (resolved) and ``manifest.json`` beside outputs.

The manifest holds package versions, seed, Mitsuba variant, git revision, the command line,
the inputs' checksums and (on :meth:`RunFolder.finish`) the checksums of every output file.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from .atomic import write_text
from .config import PROJECT_ROOT, dump_toml, to_dict

PACKAGES = ("diffcap", "mitsuba", "drjit", "torch", "numpy", "OpenEXR", "trimesh", "xatlas",
            "colour-science", "opencv-contrib-python-headless", "scipy")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def package_versions(names: Iterable[str] = PACKAGES) -> dict[str, str]:
    """Installed versions of ``names`` (``"missing"`` when not installed)."""
    out = {}
    for n in names:
        try:
            out[n] = importlib.metadata.version(n)
        except importlib.metadata.PackageNotFoundError:
            out[n] = "missing"
    return out


def git_revision() -> str:
    """``git describe``-style revision of the project checkout (``+dirty`` if modified)."""
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=PROJECT_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return (rev or "unknown") + ("+dirty" if dirty else "")


def current_variant() -> str | None:
    """The Mitsuba variant set in this process, or None if Mitsuba was never imported/set."""
    mi = sys.modules.get("mitsuba")
    try:
        return mi.variant() if mi is not None else None
    except Exception:
        return None


class RunFolder:
    """A stage's output folder.

    Args:
        out: folder to create (parents too); reused if it exists (resumable jobs).
        stage: e.g. ``"synth.performer"``.
        config: the resolved config (dict or dataclass), written as ``config.toml``.
        seed: the run's seed.
        inputs: name -> file path; their SHA-256 go into the manifest.
    """

    def __init__(self, out: str | os.PathLike, stage: str, config: Any, seed: int | None = None,
                 inputs: Mapping[str, str | os.PathLike] | None = None, extra: Mapping[str, Any] | None = None):
        self.path = Path(out)
        self.path.mkdir(parents=True, exist_ok=True)
        self.stage = stage
        self.config = config
        self.seed = seed
        self.inputs = {k: str(v) for k, v in (inputs or {}).items()}
        self.extra = dict(extra or {})
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        dump_toml(self.path / "config.toml", config)
        self._write_manifest(outputs=None, status="running")

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def manifest(self, outputs: Mapping[str, str] | None, status: str) -> dict[str, Any]:
        """The manifest as a dict (deterministic fields only in ``outputs``)."""
        return {
            "stage": self.stage,
            "status": status,
            "seed": self.seed,
            "variant": current_variant(),
            "git_revision": git_revision(),
            "versions": package_versions(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "command": sys.argv,
            "started": self.started,
            "inputs": {k: {"path": v, "sha256": sha256_file(v)} for k, v in self.inputs.items() if Path(v).is_file()},
            **self.extra,
            "outputs": outputs,
        }

    def _write_manifest(self, outputs, status):
        write_text(self.path / "manifest.json", json.dumps(self.manifest(outputs, status), indent=1, sort_keys=True))

    def finish(self, exclude: Iterable[str] = ("manifest.json",)) -> dict[str, str]:
        """List every file under the folder with its SHA-256 and mark the run complete."""
        excl = set(exclude)
        outputs = {}
        for p in sorted(self.path.rglob("*")):
            rel = p.relative_to(self.path).as_posix()
            if p.is_file() and rel not in excl and not p.name.startswith("."):
                outputs[rel] = sha256_file(p)
        self._write_manifest(outputs, "complete")
        return outputs


def config_matches(root: str | os.PathLike, config: Any) -> bool:
    """True if ``root`` holds no ``config.toml`` yet, or one equal to ``config`` (dict or dataclass),
    as :class:`RunFolder` writes it (a resumable job's check)."""
    import tomli_w

    p = Path(root) / "config.toml"
    return not p.is_file() or p.read_text() == tomli_w.dumps(to_dict(config))


def progress(iterable=None, total=None, desc: str = "", **kw):
    """A tqdm progress bar on stderr (disabled when DIFFCAP_NO_PROGRESS=1)."""
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, disable=os.environ.get("DIFFCAP_NO_PROGRESS") == "1",
                dynamic_ncols=True, **kw)
