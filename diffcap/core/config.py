"""TOML presets and typed configs.

A preset is a TOML file in one of the top-level preset folders (``scenes/``, ``synth/``,
``train/``, ``eval/``); it is named either by path or by stem (``fastage`` ->
``scenes/fastage.toml``). Config dataclasses are filled with :func:`from_dict`, which rejects
unknown keys, wrong types and values outside a ``Literal[...]``'s choices with a
:class:`ConfigError` naming the key; range checks live in each config's ``__post_init__`` (a
``ValueError`` there becomes a ConfigError too).
"""
from __future__ import annotations

import copy
import dataclasses
import os
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Mapping

import tomli_w

from .atomic import write_text
from .errors import ConfigError

PROJECT_ROOT = Path(__file__).resolve().parents[2]
PRESET_DIRS = {"scenes": "scenes", "synth": "synth", "train": "train", "eval": "eval"}


def preset_path(name: str | os.PathLike, kind: str) -> Path:
    """Resolve a preset name or path. ``kind`` is one of ``scenes``, ``synth``, ``train``, ``eval``."""
    p = Path(name)
    if p.suffix == ".toml" and p.is_file():
        return p
    cand = PROJECT_ROOT / PRESET_DIRS[kind] / f"{p.stem if p.suffix == '.toml' else name}.toml"
    if cand.is_file():
        return cand
    avail = sorted(q.stem for q in (PROJECT_ROOT / PRESET_DIRS[kind]).glob("*.toml"))
    raise ConfigError(f"preset {str(name)!r} not found (a .toml path, or one of {kind}/: {', '.join(avail)})")


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Parse a TOML file; a syntax error becomes a ConfigError naming file and line."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None


def load_preset(name: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Load a preset; a top-level ``extends = "other"`` key deep-merges onto that preset first."""
    path = preset_path(name, kind)
    data = load_toml(path)
    base = data.pop("extends", None)
    if base is not None:
        data = deep_merge(load_preset(base, kind), data)
    return data


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Recursively merge ``over`` onto a copy of ``base`` (tables merge, other values replace)."""
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def parse_override(text: str) -> dict[str, Any]:
    """``"a.b=3"`` -> ``{"a": {"b": 3}}``; the value is parsed as TOML (bare words as strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key.path=value")
    key, raw = text.split("=", 1)
    if not all(p.strip() for p in key.split(".")):
        raise ConfigError(f"override {text!r}: expected key.path=value (an empty key)")
    try:
        val = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        val = raw
    out: dict[str, Any] = {}
    cur = out
    parts = key.strip().split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = val
    return out


def _check_type(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if not any(value == c and type(value) is type(c) for c in choices):
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(repr(c) for c in choices)}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errs = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, where)
            except ConfigError as e:
                errs.append(str(e))
        raise ConfigError(errs[0] if errs else f"{where}: bad value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_check_type(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        a = args[0] if args else Any
        seq = [_check_type(v, a, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        _, vt = typing.get_args(tp) or (Any, Any)
        return {k: _check_type(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type, data: Mapping[str, Any], where: str = "config"):
    """Build the (frozen) dataclass ``cls`` from ``data``; unknown keys or wrong types raise."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _check_type(data[name], hints[name], f"{where}.{name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}: missing required key {name!r}")
    try:
        obj = cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return obj


def to_dict(obj: Any) -> Any:
    """Dataclass (nested) -> plain TOML-serialisable dict (tuples become lists, None dropped).

    Fields marked ``metadata={"documentation": True}`` (a preset's measured-runtime note) are
    left out: they describe a config, they are not part of it, so a run folder's ``config.toml``
    and its resume check do not change when the note is updated."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if getattr(obj, f.name) is not None and not f.metadata.get("documentation")}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items() if v is not None}
    return obj


def toml_roundtrip(data: Mapping[str, Any] | Any) -> dict[str, Any]:
    """A dict or dataclass as it reads back from its TOML file (tuples become lists, None dropped)."""
    return tomllib.loads(tomli_w.dumps(to_dict(data)))


def fill_absent(cls: type, stored: Mapping[str, Any]) -> dict[str, Any]:
    """A stored config of dataclass ``cls`` (a run folder's ``config.toml``, a checkpoint's model
    args) as today's code would write it, where that is known.

    - A key the stored dict lacks is filled only when its field declares what its absence means:
      ``metadata={"absent": value}``, the behaviour the code had before the field existed. That is
      not always the field's default (a field added with a new behaviour as its default must not
      declare it), so nothing is filled otherwise and the stored config differs.
    - Documentation fields (``metadata={"documentation": True}``) are dropped.
    - Nested dataclass tables are filled the same way; anything else is left as stored.
    """
    if not isinstance(stored, Mapping):
        return stored
    out = dict(stored)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("documentation"):
            out.pop(f.name, None)
        elif f.name in out:
            if dataclasses.is_dataclass(hints[f.name]):
                out[f.name] = fill_absent(hints[f.name], out[f.name])
        elif "absent" in f.metadata:
            out[f.name] = f.metadata["absent"]
    return out


def dump_toml(path: str | os.PathLike, data: Mapping[str, Any] | Any) -> None:
    """Atomically write a dict or dataclass as TOML."""
    d = to_dict(data)
    write_text(path, tomli_w.dumps(d))


def resolve_preset(name: str | os.PathLike, kind: str, overrides=()) -> dict[str, Any]:
    """A preset with ``key.path=value`` overrides (``--set``) merged on, as a plain dict."""
    data = load_preset(name, kind)
    for o in overrides or ():
        data = deep_merge(data, parse_override(o))
    return data
