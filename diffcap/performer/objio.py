"""Fast OBJ parsing with numpy for models that share one vertex order (the ICT Face Model).

Only the neutral mesh needs faces, UVs and material groups; every other shape file is read
for its ``v`` lines alone. trimesh's OBJ loader splits vertices at UV seams, which would
break the shared vertex order, so it is not used here.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..core.errors import InputError


def _lines(data: bytes, tag: bytes) -> list[bytes]:
    """The payloads of every line starting with ``tag`` (e.g. b"v "), in file order."""
    n = len(tag)
    return [ln[n:] for ln in data.split(b"\n") if ln.startswith(tag)]


def read_vertices(path: str | os.PathLike, expect: int | None = None) -> np.ndarray:
    """The ``v x y z`` lines of an OBJ as float64 (N, 3), in file order.

    Raises:
        InputError: the file is missing, unreadable, has no vertices, a non-numeric value,
            or not ``expect`` vertices.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise InputError(f"{path}: cannot read OBJ ({exc.strerror})") from None
    lines = _lines(data, b"v ")
    if not lines:
        raise InputError(f"{path}: malformed OBJ, no 'v' lines")
    try:
        vals = np.array(b" ".join(lines).split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: malformed OBJ, a 'v' line holds a non-numeric value") from None
    if vals.size % 3:
        raise InputError(f"{path}: malformed OBJ, 'v' lines must hold 3 numbers each")
    v = vals.reshape(-1, 3)
    if expect is not None and v.shape[0] != expect:
        raise InputError(f"{path}: {v.shape[0]} vertices, expected {expect} (same vertex order as the neutral mesh)")
    if not np.isfinite(v).all():
        raise InputError(f"{path}: vertex coordinates hold NaN/Inf")
    return v


@dataclass(frozen=True)
class ObjMesh:
    """A polygon OBJ triangulated, UVs per face corner.

    Fields:
        positions: float64 (N, 3) in file order.
        faces: int32 (F, 3) vertex indices (fans of the polygons, orientation kept).
        uv: float64 (T, 2) texture coordinates as stored (may span UDIM tiles u > 1).
        face_uv: int32 (F, 3) indices into ``uv``; all -1 when the faces carry no vt indices.
        material: int32 (F,) index into ``materials`` per triangle.
        materials: tuple of usemtl names in order of first use.
        source_face: int32 (F,) index of the OBJ polygon each triangle came from.
    """

    positions: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    material: np.ndarray
    materials: tuple
    source_face: np.ndarray


def read_obj(path: str | os.PathLike) -> ObjMesh:
    """Parse an OBJ with ``v``, ``vt``, ``usemtl`` and ``f v[/vt][/vn]`` records; polygons are fanned
    into triangles. Raises InputError on a missing file, no faces or a bad index."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise InputError(f"{path}: cannot read OBJ ({exc.strerror})") from None
    v = read_vertices(path)
    uv_lines, faces, fuv, mats, src = [], [], [], [], []
    mat_names: list[str] = []
    cur = -1
    nf = 0
    for line in data.split(b"\n"):
        if line.startswith(b"vt "):
            uv_lines.append(line[3:])
        elif line.startswith(b"usemtl"):
            name = line.split()[1].decode() if len(line.split()) > 1 else ""
            if name not in mat_names:
                mat_names.append(name)
            cur = mat_names.index(name)
        elif line.startswith(b"f "):
            corners = [c.split(b"/") for c in line[2:].split()]
            try:
                vi = [int(c[0]) for c in corners]
                ti = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]  # 0: no vt
            except ValueError:
                raise InputError(f"{path}: malformed OBJ face line {line[:60]!r} (expected v[/vt] indices)") from None
            if len(vi) < 3:
                raise InputError(f"{path}: malformed OBJ face line {line[:60]!r} (fewer than 3 corners)")
            for k in range(1, len(vi) - 1):
                faces.append((vi[0], vi[k], vi[k + 1]))
                fuv.append((ti[0], ti[k], ti[k + 1]))
                mats.append(cur)
                src.append(nf)
            nf += 1
    if not faces:
        raise InputError(f"{path}: malformed OBJ, no faces")
    try:
        uv = np.array(b" ".join(uv_lines).split(), dtype=np.float64).reshape(-1, 2)
    except ValueError:
        raise InputError(f"{path}: malformed OBJ 'vt' lines") from None
    faces = np.asarray(faces, np.int64)
    fuv = np.asarray(fuv, np.int64)
    no_vt = fuv == 0
    if no_vt.any() and not no_vt.all():
        raise InputError(f"{path}: malformed OBJ, some faces have vt indices and some do not")
    faces = np.where(faces < 0, faces + len(v) + 1, faces) - 1
    if no_vt.all():
        fuv = np.full_like(faces, -1)  # no UVs: every corner -1
    else:
        fuv = np.where(fuv < 0, fuv + len(uv) + 1, fuv) - 1
        if fuv.min() < 0 or fuv.max() >= len(uv):
            raise InputError(f"{path}: malformed OBJ, a vt index is out of range")
    if faces.min() < 0 or faces.max() >= len(v):
        raise InputError(f"{path}: malformed OBJ, a face index is out of range")
    return ObjMesh(v, faces.astype(np.int32), uv, fuv.astype(np.int32), np.asarray(mats, np.int32),
                   tuple(mat_names), np.asarray(src, np.int32))
