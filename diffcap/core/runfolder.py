"""Run folders: every stage writes ``config.toml`` (resolved) and ``manifest.json`` beside outputs.

The manifest holds the folder's kind (:data:`KINDS`), package versions, seed, Mitsuba variant, git
revision, the CPU vector ISA torch's kernels are capped at (``cpu_isa``, diffcap/core/numerics.py),
the command that wrote it, the inputs' checksums and (on :meth:`RunFolder.finish`) the
checksums of every output file.

A folder holds one run. Writing into an existing folder (:func:`prepare_out`, :class:`RunFolder`):

- a file, or a non-empty folder that is not a diffcap run folder: refused, even with ``--force``;
- a run folder of another kind: refused (``--force`` removes its contents first);
- the same kind with another config, seed or inputs: refused (``--force`` removes its contents first);
- the same kind, config, seed and inputs: the run resumes (or reruns) into it.

Configs are compared after :func:`stored_config`: a key the stored file lacks is filled only where
its field declares what its absence means (the behaviour before the field existed; dataclass
configs only), and documentation fields are dropped. A folder written before such a field existed
therefore still resumes; one that lacks any other key is refused.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from .atomic import write_text
from .config import PROJECT_ROOT, dump_toml, fill_absent, toml_roundtrip
from . import numerics
from .errors import ConfigError, InputError

# The kind of run folder each stage writes (the manifest's ``kind``); a stage not listed is its own kind.
KINDS = {
    "stage.show": "stage",
    "synth.performer": "performer",
    "synth.capture": "capture",
    "recover.photometric": "recovery",
    "recover.geometry": "geometry",
    "recover.stabilize": "stabilize",
    "validate": "validation",
    "dataset.build": "dataset",
    "asset.train": "training",
    "asset.infer": "inference",
    "demo": "demo",
    "evaluation": "eval",
}

# The command that is running (``diffcap`` + its arguments); :func:`diffcap.cli.main` sets it, so a
# step the demo runs records its own command rather than ``diffcap demo``.
COMMAND: list[str] | None = None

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


def kind_of(stage: str) -> str:
    """The run-folder kind of a stage name (``"synth.capture"`` -> ``"capture"``)."""
    return KINDS.get(stage, stage)


def read_manifest(root: str | os.PathLike) -> dict[str, Any] | None:
    """The manifest of run folder ``root`` (None when it has none); a damaged one raises InputError."""
    p = Path(root) / "manifest.json"
    if not p.is_file():
        return None
    try:
        man = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: unreadable manifest ({exc}); use a new --out") from None
    if not isinstance(man, dict):
        raise InputError(f"{p}: not a diffcap manifest; use a new --out")
    return man


def _manifest_kind(man: Mapping[str, Any]) -> str:
    return str(man.get("kind") or kind_of(str(man.get("stage", "unknown"))))


def _clear(root: Path, keep_runs: bool = False) -> None:
    """Remove everything inside run folder ``root`` (the folder itself stays); with ``keep_runs``
    sub-folders that are run folders themselves (e.g. a validation's ``recovered/``) stay."""
    for child in sorted(root.iterdir()):
        if child.is_dir() and not child.is_symlink():
            if not (keep_runs and (child / "manifest.json").is_file()):
                shutil.rmtree(child)
        else:
            child.unlink()


def will_replace(root: str | os.PathLike) -> bool:
    """True if a command was told (``--force``) to replace ``root``: its old contents do not count."""
    return Path(root).resolve() in _FORCED


def _check_out(root: Path, kind: str, force: bool) -> None:
    if root.exists() and not root.is_dir():
        raise InputError(f"--out {root}: exists and is not a folder")
    if root.is_dir():
        is_run = (root / "manifest.json").is_file()
        if not is_run and any(not c.name.startswith(".") for c in root.iterdir()):
            raise InputError(f"--out {root}: a non-empty folder that is not a diffcap run folder; use a new --out")
        if is_run and not force:
            old = _manifest_kind(read_manifest(root))
            if old != kind:
                raise InputError(f"--out {root}: holds a {old} run, not a {kind} run; "
                                 "use a new --out (or --force to replace it)")
        if not os.access(root, os.W_OK | os.X_OK):
            raise InputError(f"--out {root}: folder is not writable")
        return
    parent = root.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"--out {root}: cannot create the folder ({parent} is not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"--out {root}: cannot create the folder ({parent} is not writable)")


_FORCED: set[Path] = set()  # folders a command was told to replace (--force); emptied when the run opens them


def forget_forced() -> None:
    """Drop pending ``--force`` requests (the CLI calls it when a command ends)."""
    _FORCED.clear()


def prepare_out(out: str | os.PathLike, stage: str, force: bool = False) -> Path:
    """Check, before a command reads its inputs, that ``out`` can take a ``stage`` run.

    A file, an uncreatable path, or a non-empty folder that is not a run folder raise InputError;
    so does a run folder of another kind unless ``force``. With ``force`` the folder's old contents
    are removed when the stage's :class:`RunFolder` opens it (after its inputs were checked), so a
    refused run leaves the old folder as it was. Nothing is created here.
    """
    root = Path(out)
    _check_out(root, kind_of(stage), force)
    if force:
        _FORCED.add(root.resolve())
    return root


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, Mapping):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def _short(v: Any, n: int = 60) -> str:
    """repr of a config value, cut to ``n`` characters (a one-line error stays one readable line)."""
    r = repr(v)
    return r if len(r) <= n else r[:n - 3] + "..."


def config_difference(old: Mapping[str, Any], new: Mapping[str, Any], limit: int = 3) -> str:
    """``"frames: 12 -> 5, seed: 0 -> 1"``: the first ``limit`` differing keys of two config dicts."""
    a, b = _flat(old), _flat(new)
    diff = [f"{k}: {_short(a.get(k, '(unset)'))} -> {_short(b.get(k, '(unset)'))}" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)]
    more = f" (+{len(diff) - limit} more)" if len(diff) > limit else ""
    return ", ".join(diff[:limit]) + more


def stored_config(old: Mapping[str, Any], config: Any) -> dict[str, Any]:
    """The stored config ``old`` as ``config`` would be written today: for a dataclass ``config``,
    :func:`~diffcap.core.config.fill_absent` (keys whose absence has a declared meaning are filled,
    documentation fields dropped); a plain dict ``config`` leaves ``old`` unchanged."""
    import dataclasses

    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        return dict(old)
    return toml_roundtrip(fill_absent(type(config), old))


class RunFolder:
    """A stage's output folder.

    Args:
        out: folder to create (parents too); resumed if it holds a run of the same kind, config,
            seed and inputs; any other existing content is refused (see the module docstring).
        stage: e.g. ``"synth.performer"``; its kind (:data:`KINDS`) goes into the manifest.
        config: the resolved config (dict or dataclass), written as ``config.toml``.
        seed: the run's seed.
        inputs: name -> file path; their SHA-256 go into the manifest.
        force: remove the folder's old contents first (what ``--force`` does).
        resumable: a rerun into the folder keeps its outputs (the stage skips what is done: captures,
            recoveries, training); otherwise a rerun removes the old outputs first, so a run with
            fewer frames leaves no stale files behind and the manifest lists only what it wrote.
    """

    def __init__(self, out: str | os.PathLike, stage: str, config: Any, seed: int | None = None,
                 inputs: Mapping[str, str | os.PathLike] | None = None, extra: Mapping[str, Any] | None = None,
                 force: bool = False, resumable: bool = False):
        self.stage = stage
        self.kind = kind_of(stage)
        self.path = Path(out)
        self.config = config
        self.seed = seed
        self.inputs = {k: str(v) for k, v in (inputs or {}).items()}
        self.extra = dict(extra or {})
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        force = force or will_replace(self.path)
        _check_out(self.path, self.kind, force)
        if force and self.path.is_dir():
            _clear(self.path)
        elif self._check_same_run() and not resumable:
            _clear(self.path, keep_runs=True)
        _FORCED.discard(self.path.resolve())
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--out {self.path}: cannot create the folder ({exc.strerror or exc})") from None
        dump_toml(self.path / "config.toml", config)
        self._write_manifest(outputs=None, status="running")

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def _input_sums(self) -> dict[str, dict[str, str]]:
        return {k: {"path": v, "sha256": sha256_file(v)} for k, v in self.inputs.items() if Path(v).is_file()}

    def _check_same_run(self) -> bool:
        """Refuse to resume into a folder whose run had another config, seed or inputs; True if the
        folder holds an earlier run of this one."""
        if read_manifest(self.path) is None:
            return False
        what = run_difference(self.path, self.config, self.seed, self._input_sums())
        if what.startswith(("no config.toml", "an unreadable config.toml")):
            raise ConfigError(f"--out {self.path}: holds a {self.kind} run with {what}; use a new --out "
                              "(or --force to replace it)")
        if what:
            raise ConfigError(f"--out {self.path}: holds a {self.kind} run with {what}; rerun with its settings "
                              "to resume, or use a new --out (or --force to replace it)")
        return True

    def manifest(self, outputs: Mapping[str, str] | None, status: str) -> dict[str, Any]:
        """The manifest as a dict (deterministic fields only in ``outputs``)."""
        return {
            "kind": self.kind,
            "stage": self.stage,
            "status": status,
            "seed": self.seed,
            "variant": current_variant(),
            "git_revision": git_revision(),
            "versions": package_versions(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpu_isa": numerics.describe(),
            "command": shlex.join(COMMAND if COMMAND is not None else sys.argv),
            "started": self.started,
            "inputs": self._input_sums(),
            **self.extra,
            "outputs": outputs,
        }

    def _write_manifest(self, outputs, status):
        write_text(self.path / "manifest.json", json.dumps(self.manifest(outputs, status), indent=1, sort_keys=True))

    def finish(self, exclude: Iterable[str] = ("manifest.json",)) -> dict[str, str]:
        """List every file under the folder with its SHA-256 and mark the run complete.

        A sub-folder that is a run folder itself (has a ``manifest.json``) lists its own files.
        """
        excl = set(exclude)
        nested = {p.parent for p in self.path.rglob("manifest.json") if p.parent != self.path}
        outputs = {}
        for p in sorted(self.path.rglob("*")):
            rel = p.relative_to(self.path).as_posix()
            if p.is_file() and rel not in excl and not p.name.startswith(".") \
                    and not any(n in p.parents for n in nested):
                outputs[rel] = sha256_file(p)
        self._write_manifest(outputs, "complete")
        return outputs


def config_matches(root: str | os.PathLike, config: Any) -> bool:
    """True where :func:`config_mismatch` finds nothing."""
    return config_mismatch(root, config) == ""


def config_mismatch(root: str | os.PathLike, config: Any) -> str:
    """Why a resumable job may not write into ``root`` with ``config`` (dict or dataclass), as
    :class:`RunFolder` compares them (:func:`stored_config`): ``""`` if ``root`` holds no
    ``config.toml`` yet, one equal to ``config``, or is to be replaced (``--force``); else the
    clause :func:`run_difference` gives (``"another config (frames: 12 -> 5)"``, ``"an unreadable
    config.toml (...)"``, ``"no config.toml"``)."""
    return "" if will_replace(root) else _config_problem(Path(root), config)[1]


def config_difference_of(root: str | os.PathLike, config: Any) -> str:
    """What differs between ``root``'s ``config.toml`` and ``config`` (:func:`config_difference`
    after :func:`stored_config`): ``""`` when they agree or the folder has none yet; a sentence when
    the file cannot be read or is missing beside a manifest."""
    return _config_problem(Path(root), config)[0]


def _config_problem(root: Path, config: Any) -> tuple[str, str]:
    """(the bare difference :func:`config_difference_of` gives, the clause :func:`run_difference`
    gives): both ``""`` when ``root``'s ``config.toml`` agrees with ``config`` or there is none yet."""
    import tomllib

    p = root / "config.toml"
    if not p.is_file():
        return ("", "") if read_manifest(root) is None else ("no config.toml",) * 2
    try:
        old = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return (f"an unreadable config.toml ({exc})",) * 2
    new = toml_roundtrip(config)
    old = stored_config(old, config)
    if old == new:
        return "", ""
    what = config_difference(old, new)
    return what, f"another config ({what})"


_ANY_SEED = object()


def run_difference(root: str | os.PathLike, config: Any, seed: Any = _ANY_SEED,
                   input_sums: Mapping[str, Mapping[str, str]] | None = None) -> str:
    """Whether ``root`` holds a run of ``config`` (:func:`stored_config`), with ``seed`` (checked
    only where given) and inputs of these checksums (name -> ``{"sha256": ...}``, checked only
    where given and recorded): ``""`` when it does or the folder has no ``config.toml`` yet, else
    the first difference, ``"another config (frames: 3 -> 2)"``, ``"another seed (0 -> 1)"``,
    ``"other inputs (csv changed)"``, ``"an unreadable config.toml (...)"`` or ``"no config.toml"``
    (a manifest without one). The one
    same-run query of :class:`RunFolder` and of the steps that reuse a finished folder."""
    root = Path(root)
    what = _config_problem(root, config)[1]
    if what:
        return what
    man = read_manifest(root)
    if man is None:  # killed between config.toml and the manifest: nothing else recorded
        return ""
    if seed is not _ANY_SEED and man.get("seed") != seed:
        return f"another seed ({man.get('seed')} -> {seed})"
    if input_sums:
        sums = {k: v.get("sha256") for k, v in (man.get("inputs") or {}).items() if isinstance(v, Mapping)}
        changed = [k for k, v in input_sums.items() if k in sums and sums[k] != v["sha256"]]
        if changed:
            return f"other inputs ({', '.join(changed)} changed)"
    return ""


def progress(iterable=None, total=None, desc: str = "", **kw):
    """A tqdm progress bar on stderr (disabled when DIFFCAP_NO_PROGRESS=1)."""
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, disable=os.environ.get("DIFFCAP_NO_PROGRESS") == "1",
                dynamic_ncols=True, **kw)
