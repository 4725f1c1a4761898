"""OpenEXR read/write with named channels, float32 or half, grouped into layers.

Channel naming: a *layer* ``name`` with C components is stored as channels ``name.R``,
``name.G``, ``name.B`` (C=3), ``name.Y`` (C=1 with ``components="Y"``), or with the
components given explicitly (e.g. ``"XYZ"`` for normals, ``"UV"`` for texture coordinates).
The empty layer name stores bare ``R``, ``G``, ``B``. Arrays are (H, W) or (H, W, C).

OpenEXR 3.x writes the raw buffer of a non-contiguous numpy view (wrong pixels, no error;
AcademySoftwareFoundation/openexr#1929), so every array is made contiguous here.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import OpenEXR

from .atomic import atomic_path
from .errors import InputError

THREADS = max(1, min(8, os.cpu_count() or 1))
"""OpenEXR's own threads for compressing and decompressing one file's scanline blocks (the bytes
written and the pixels read do not depend on it)"""

COMPRESSION = {"zip": OpenEXR.ZIP_COMPRESSION, "rle": OpenEXR.RLE_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}
"""lossless scanline compressions :func:`write_exr` offers: 'zip' (the default, smallest), 'rle' (far
less CPU to write and read, larger where the data vary, small where they repeat), 'none'"""

_DEFAULT_COMPONENTS = {1: ("Y",), 2: ("U", "V"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


def _channel_names(layer: str, ncomp: int, components: str | Iterable[str] | None) -> list[str]:
    comps = tuple(components) if components is not None else _DEFAULT_COMPONENTS.get(ncomp)
    if comps is None:
        comps = tuple(str(i) for i in range(ncomp))
    if len(comps) != ncomp:
        raise ValueError(f"layer {layer!r}: {ncomp} channels but components {comps}")
    if ncomp == 1 and components is None and layer:
        return [layer]
    return [f"{layer}.{c}" if layer else c for c in comps]


def write_exr(
    path: str | os.PathLike,
    layers: Mapping[str, np.ndarray],
    *,
    half: bool | Iterable[str] = False,
    components: Mapping[str, str | Iterable[str]] | None = None,
    metadata: Mapping[str, object] | None = None,
    compression: str = "zip",
    origin: tuple[int, int] = (0, 0),
    display_size: tuple[int, int] | None = None,
) -> Path:
    """Write layers to one scanline EXR (ZIP compression unless ``compression`` names another of
    :data:`COMPRESSION`), atomically.

    Args:
        path: destination ``.exr``.
        layers: layer name -> array of shape (H, W) or (H, W, C); float arrays are stored as
            FLOAT (or HALF, see ``half``), uint32 arrays as UINT. All layers share H, W.
        half: True to store every float layer as HALF, or the names of the layers to store so.
        components: per-layer component names, e.g. ``{"n": "XYZ"}``.
        metadata: JSON-serialisable values stored in the header attribute ``diffcap``.
        origin, display_size: the layers are the pixels ``[y0:y0+H, x0:x0+W]`` (origin ``(x0, y0)``)
            of an image of ``display_size`` (width, height), stored as the EXR's data window inside
            its display window; :func:`read_exr` gives back the whole display window, zero outside
            the data window. None: the layers are the whole image.

    Returns:
        The path written.
    """
    path = Path(path)
    components = dict(components or {})
    half_set = set(layers) if half is True else set(half or ())
    channels: dict[str, np.ndarray] = {}
    shape = None
    for name, arr in layers.items():
        arr = np.asarray(arr)
        if arr.ndim == 2:
            arr = arr[..., None]
        if arr.ndim != 3:
            raise ValueError(f"layer {name!r}: expected (H, W) or (H, W, C), got {arr.shape}")
        if shape is None:
            shape = arr.shape[:2]
        elif arr.shape[:2] != shape:
            raise ValueError(f"layer {name!r}: size {arr.shape[:2]} differs from {shape}")
        if arr.dtype == np.uint32:
            dt = np.uint32
        elif name in half_set:
            dt = np.float16
        else:
            dt = np.float32
        names = _channel_names(name, arr.shape[2], components.get(name))
        for i, cname in enumerate(names):
            if cname in channels:
                raise ValueError(f"duplicate EXR channel {cname!r}")
            channels[cname] = np.ascontiguousarray(arr[..., i], dtype=dt)
    if not channels:
        raise ValueError("write_exr: no layers")
    if compression not in COMPRESSION:
        raise ValueError(f"EXR compression must be one of {', '.join(COMPRESSION)}, got {compression!r}")
    header = {"compression": COMPRESSION[compression], "type": OpenEXR.scanlineimage}
    if display_size is None and tuple(origin) != (0, 0):
        raise ValueError("write_exr: an origin needs the display_size it lies in")
    if display_size is not None:
        (x0, y0), (dw, dh), (h, w) = (int(v) for v in origin), (int(v) for v in display_size), shape
        if x0 < 0 or y0 < 0 or x0 + w > dw or y0 + h > dh:
            raise ValueError(f"data window {w}x{h} at ({x0}, {y0}) is not inside the {dw}x{dh} display window")
        header["dataWindow"] = (np.array([x0, y0], np.int32), np.array([x0 + w - 1, y0 + h - 1], np.int32))
        header["displayWindow"] = (np.array([0, 0], np.int32), np.array([dw - 1, dh - 1], np.int32))
    if metadata:
        header["diffcap"] = json.dumps(dict(metadata), sort_keys=True)
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels, num_threads=THREADS) as f:
            f.write(str(tmp))
    return path


def read_exr(
    path: str | os.PathLike,
    *,
    expect: Iterable[str] | None = None,
    allow_nonfinite: bool = False,
    only: Iterable[str] | None = None,
) -> dict[str, np.ndarray]:
    """Read every channel of an EXR into ``{channel name: (H, W) array}``.

    Args:
        path: the file.
        expect: channel names that must be present (a layer name alone stands for all of its
            channels, e.g. ``"rgb"`` matches ``rgb.R``...). Missing ones raise InputError.
        allow_nonfinite: if False, NaN or Inf in any float channel returned raises InputError.
        only: channel or layer names (as in ``expect``) to return; the others are decoded (a
            scanline block holds every channel) but dropped unchecked. None: every channel.

    Arrays are the file's display window (the image): pixels outside its data window (what the
    writer stored) read as 0, and stored pixels outside the display window are left out.

    Raises:
        InputError: the file is missing, not an EXR, truncated, lacks a channel, or holds
            NaN/Inf. The message names the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: EXR file not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True, num_threads=THREADS) as f:
            chans = {name: np.asarray(ch.pixels) for name, ch in f.channels().items()}
            windows = _windows(f.header())
    except Exception as exc:  # OpenEXR raises RuntimeError/OSError with long messages
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: corrupt or truncated EXR ({msg})") from None
    if not chans:
        raise InputError(f"{path}: EXR holds no channels")
    if expect is not None:
        missing = []
        for want in expect:
            if want not in chans and not any(c.startswith(want + ".") for c in chans):
                missing.append(want)
        if missing:
            raise InputError(f"{path}: missing EXR channel(s) {', '.join(missing)}; has {', '.join(sorted(chans))}")
    if only is not None:
        keep = tuple(only)
        chans = {c: a for c, a in chans.items() if c in keep or (c.split(".")[0] if "." in c else "") in keep}
    if not allow_nonfinite:
        for name, a in chans.items():
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                bad = int((~np.isfinite(a)).sum())
                raise InputError(f"{path}: channel {name} holds {bad} NaN/Inf value(s)")
    return _in_display_window(chans, windows)


def _windows(header) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """(data window, display window) of a header, each (x0, y0, x1, y1) inclusive."""
    def box(key):
        lo, hi = header[key]
        return int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])

    return box("dataWindow"), box("displayWindow")


def _in_display_window(arrays: dict[str, np.ndarray], windows) -> dict[str, np.ndarray]:
    """Arrays of a file's data window placed in its display window, zero outside (what a writer
    leaves out of the data window, :func:`write_exr`'s ``origin`` and ``display_size``); the arrays
    themselves when the two windows are the same."""
    (dx0, dy0, dx1, dy1), (X0, Y0, X1, Y1) = windows
    if (dx0, dy0, dx1, dy1) == (X0, Y0, X1, Y1):
        return arrays
    x0, y0, x1, y1 = max(dx0, X0), max(dy0, Y0), min(dx1, X1), min(dy1, Y1)
    out = {}
    for name, a in arrays.items():
        full = np.zeros((Y1 - Y0 + 1, X1 - X0 + 1) + a.shape[2:], a.dtype)
        if x0 <= x1 and y0 <= y1:
            full[y0 - Y0:y1 - Y0 + 1, x0 - X0:x1 - X0 + 1] = a[y0 - dy0:y1 - dy0 + 1, x0 - dx0:x1 - dx0 + 1]
        out[name] = full
    return out


def read_metadata(path: str | os.PathLike) -> dict:
    """The ``diffcap`` JSON header attribute written by :func:`write_exr` (``{}`` if absent)."""
    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            raw = f.header().get("diffcap")
    except Exception as exc:
        raise InputError(f"{path}: corrupt or truncated EXR ({exc})") from None
    if raw is None:
        return {}
    return json.loads(raw if isinstance(raw, str) else raw.decode())


def layer(channels: Mapping[str, np.ndarray], name: str, components: str | Iterable[str] | None = None,
          *, source: str | os.PathLike = "<exr>") -> np.ndarray:
    """Stack a layer's channels back into (H, W, C) float32 (uint32 stays uint32).

    ``components`` defaults to whatever suffixes exist in order R,G,B,A / X,Y,Z / U,V / Y.
    """
    if components is None:
        if name in channels:
            return channels[name][..., None]
        for comps in (("R", "G", "B", "A"), ("R", "G", "B"), ("X", "Y", "Z"), ("U", "V"), ("Y",)):
            if all(f"{name}.{c}" in channels for c in comps):
                components = comps
                break
        else:
            raise InputError(f"{source}: no layer {name!r}; channels are {', '.join(sorted(channels))}")
    keys = [f"{name}.{c}" if name else c for c in components]
    missing = [k for k in keys if k not in channels]
    if missing:
        raise InputError(f"{source}: missing EXR channel(s) {', '.join(missing)}")
    arrs = [channels[k] for k in keys]
    out = np.stack(arrs, axis=-1)
    return out if out.dtype == np.uint32 else out.astype(np.float32, copy=False)


def read_layers(path: str | os.PathLike, names: Mapping[str, str | None] | Iterable[str], *,
                allow_nonfinite: bool = False, shape: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """Read named layers from ``path`` as (H, W, C) arrays, checking presence and optional size."""
    names = dict(names) if isinstance(names, Mapping) else {n: None for n in names}
    out = _read_interleaved(path, names, allow_nonfinite)
    if out is None:
        chans = read_exr(path, expect=list(names), allow_nonfinite=allow_nonfinite, only=list(names))
        out = {n: layer(chans, n, comps, source=path) for n, comps in names.items()}
    if shape is not None:
        for n, a in out.items():
            if a.shape[:2] != tuple(shape):
                raise InputError(f"{path}: layer {n} is {a.shape[1]}x{a.shape[0]}, expected {shape[1]}x{shape[0]}")
    return out


_RGBA = {3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


def _read_interleaved(path, names: Mapping[str, str | Iterable[str] | None], allow_nonfinite: bool):
    """:func:`read_layers` of RGB(A) layers straight into (H, W, C) arrays: OpenEXR fills them
    interleaved (``separate_channels=False`` groups ``L.R, L.G, L.B[, L.A]`` into ``L``), which saves
    :func:`layer`'s stacking copy (a 4096x2304 ``rgb`` read: 0.053 s of CPU against 0.082 s,
    docs/SCALE.md).
    None, and nothing read, unless every name asks for such a layer (components RGB or unnamed,
    not the bare ``R, G, B`` channels, which OpenEXR groups under ``RGB``, nor a dotted name); None
    too when the file does not hold them so (or holds other channels under the same layer) or
    cannot be read: :func:`read_exr` then reads it and says why."""
    if not names or any(n in ("", "RGB", "RGBA") or "." in n or (c is not None and tuple(c) != _RGBA[3])
                        for n, c in names.items()):
        return None
    if not Path(path).is_file():
        return None
    try:
        with OpenEXR.File(str(path), separate_channels=False, num_threads=THREADS) as f:
            chans = {name: np.asarray(ch.pixels) for name, ch in f.channels().items()}
            windows = _windows(f.header())
    except Exception:
        return None
    out, bad = {}, []
    for n, c in names.items():
        a = chans.get(n)
        if a is None or a.ndim != 3 or a.shape[-1] not in _RGBA or (c is not None and a.shape[-1] != 3):
            return None
        if any(k.startswith(n + ".") for k in chans):  # other channels under the layer: read_exr checks them too
            return None
        if not allow_nonfinite and a.dtype.kind == "f" and not np.isfinite(a).all():
            for i, comp in enumerate(_RGBA[a.shape[-1]]):
                if not np.isfinite(a[..., i]).all():
                    bad.append((f"{n}.{comp}", int((~np.isfinite(a[..., i])).sum())))
        out[n] = a if a.dtype == np.uint32 else a.astype(np.float32, copy=False)
    if bad:  # the first in channel-name order, as read_exr reports it
        name, count = min(bad)
        raise InputError(f"{path}: channel {name} holds {count} NaN/Inf value(s)")
    return _in_display_window(out, windows)
