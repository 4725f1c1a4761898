"""The recovered-maps files: ``frames/fNNNN/maps.exr`` (UV maps) and ``frames/fNNNN/views/<camera>.exr``
(a camera's image-space estimates), written by ``recover photometric`` and ``recover stabilize``,
read by stabilization, validation and the training-set builder. This module is their only reader
and writer.

``maps.exr`` layers (float32, S x S texels, OBJ UV convention, docs/NOTATION.md):

==================  ========  ==============================================================
layer               channels  holds
==================  ========  ==============================================================
albedo              RGB       rho_d, linear RGB
specular            Y         rho_s
normal              XYZ       object-space (world) shading normal
normal_tangent      XYZ       tangent-space normal (Mitsuba ``normalmap``, OpenGL Y+)
normal_specular     XYZ       specular normal, world
normal_diffuse_r/g/b XYZ      per-channel diffuse normals, world
weight              Y         merge weight (0: texel not seen)
views               Y         number of views that saw the texel
==================  ========  ==============================================================

``recover stabilize`` writes albedo, specular, normal_tangent and weight only. ``views/<camera>.exr``
(H x W of the camera; the file may store only a window of it, read back whole, :func:`write_view`): albedo (RGB), specular, normal, normal_specular, normal_diffuse_r/g/b (XYZ,
world), spec_conf, diffuse_full, specular_full (RGB), mask. ``maps.exr`` is a frame's last file:
a frame is complete once it exists (resume).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core import exr
from ..core.errors import InputError
from ..core.frames import frame_dir, list_frames

MAPS = "maps.exr"
COMPONENTS = {"albedo": "RGB", "diffuse_full": "RGB", "specular_full": "RGB",
              **{k: "XYZ" for k in ("normal", "normal_specular", "normal_tangent", "normal_diffuse_r",
                                    "normal_diffuse_g", "normal_diffuse_b")}}
"""EXR components of the vector layers (the others are single-channel)."""
UV_LAYERS = ("albedo", "specular", "normal", "normal_tangent", "normal_specular", "weight", "views",
             "normal_diffuse_r", "normal_diffuse_g", "normal_diffuse_b")
VIEW_LAYERS = ("albedo", "specular", "normal", "normal_specular", "spec_conf", "diffuse_full", "specular_full",
               "mask", "normal_diffuse_r", "normal_diffuse_g", "normal_diffuse_b")


def maps_path(root: str | os.PathLike, f: int) -> Path:
    """``ROOT/frames/fNNNN/maps.exr``."""
    return frame_dir(root, f) / MAPS


def view_path(root: str | os.PathLike, f: int, camera: str) -> Path:
    """``ROOT/frames/fNNNN/views/<camera>.exr``."""
    return frame_dir(root, f) / "views" / f"{camera}.exr"


def map_frames(root: str | os.PathLike) -> list[int]:
    """Frames of a recovered run that have their ``maps.exr``, sorted."""
    return list_frames(root, MAPS)


def _write(path: Path, layers: dict, metadata: dict, compression: str = "zip", **window) -> None:
    exr.write_exr(path, layers, components={k: c for k, c in COMPONENTS.items() if k in layers}, metadata=metadata,
                  compression=compression, **window)


def _read(path: Path, known, require) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise InputError(f"{path}: missing")
    ch = exr.read_exr(path)
    present = {c.split(".")[0] for c in ch}
    missing = [n for n in require if n not in present]
    if missing:
        raise InputError(f"{path}: missing layer(s) {', '.join(missing)}")
    out = {}
    for name in known:
        if name in present:
            a = exr.layer(ch, name, COMPONENTS.get(name), source=path)
            out[name] = a[..., 0] if a.shape[-1] == 1 else a
    return out


def write_maps(root: str | os.PathLike, f: int, layers: dict[str, np.ndarray], compression: str = "zip",
               **metadata) -> None:
    """Write frame f's ``maps.exr`` (any subset of the layers above; header ``frame`` + ``metadata``;
    ``compression``: one of :data:`diffcap.core.exr.COMPRESSION`, all lossless)."""
    bad = sorted(set(layers) - set(UV_LAYERS))
    if bad:
        raise ValueError(f"maps.exr: unknown layer(s) {bad}")
    _write(maps_path(root, f), layers, {"frame": int(f), **metadata}, compression)


def read_maps(root: str | os.PathLike, f: int, require=("albedo", "specular", "normal_tangent")) -> dict[str, np.ndarray]:
    """Layer -> float32 (S, S[, 3]) of frame f's ``maps.exr`` (every layer present; those in
    ``require`` must be); InputError names the file if it is missing or lacks one."""
    return _read(maps_path(root, f), UV_LAYERS, require)


def write_view(root: str | os.PathLike, f: int, camera: str, layers: dict[str, np.ndarray],
               compression: str = "zip", window: tuple[int, int, int, int] | None = None) -> None:
    """Write one camera's image-space estimates, ``frames/fNNNN/views/<camera>.exr`` (``compression`` as
    :func:`write_maps`). ``window``: the layers cover only pixels ``[y0:y0+h, x0:x0+w]`` of the
    camera's ``W x H`` image, ``(x0, y0, W, H)``: stored as the file's data window, and
    :func:`read_view` reads the whole image back (zero outside it, as outside the mask)."""
    win = {} if window is None else {"origin": window[:2], "display_size": window[2:]}
    _write(view_path(root, f, camera), layers, {"frame": int(f), "camera": camera}, compression, **win)


def read_view(root: str | os.PathLike, f: int, camera: str) -> dict[str, np.ndarray]:
    """Layer -> float32 (H, W[, 3]) of ``frames/fNNNN/views/<camera>.exr`` (all of VIEW_LAYERS required)."""
    return _read(view_path(root, f, camera), VIEW_LAYERS, VIEW_LAYERS)
