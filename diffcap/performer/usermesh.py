"""A user's own head mesh as a face model: ``--model head.obj|head.ply|head.glb|head.gltf``.

What the file must hold and what the model makes of it (docs/PERFORMER_LAYOUT.md, "Your own head"):

- **Geometry**: triangles or polygons (fanned into triangles). OBJ is read by :mod:`.objio` (the
  file's vertex order is kept, which sibling blendshape OBJs rely on), PLY by trimesh, glTF
  (``.glb``/``.gltf``) by pygltflib, because trimesh drops glTF morph targets. Vertices that a
  format splits at UV seams (PLY, glTF) are welded back by position (and shape offsets).
- **Frame**: +y up, +z out of the face, +x the face's own left (the ICT's and glTF's axes);
  the centre of the bounding box is moved to the world origin (the head centre).
- **Units**: metres. The largest bounding-box side decides: 0.1-1 is read as metres, 10-100
  as centimetres, 100-1000 as millimetres (the choice is recorded in the model's notes and in
  ``performer.json``); anything else is refused.
- **UVs**: the file's (OBJ ``vt``, PLY per-vertex texture coordinates, glTF ``TEXCOORD_0`` with
  v flipped to the OBJ convention, v up), when every triangle has them inside [0, 1];
  otherwise xatlas makes an atlas.
- **Expressions**: blendshapes named with ICT names (``eyeBlink_L``) or ARKit names
  (``eyeBlinkLeft``, case ignored): for an OBJ, the other ``*.obj`` files of its folder whose
  name is such a name (same vertex count and order); for glTF, morph targets named in the
  mesh's (else the primitive's) ``extras.targetNames``. ARKit's Left is the face's own left
  (+x) and becomes ``_L``; ARKit's one-sided ``browInnerUp``/``cheekPuff`` are split into
  ``_L``/``_R`` by a 2 cm wide ramp across x = 0 (the halves sum to the original). Unknown
  names and ``tongueOut`` are ignored and listed in the notes. Shapes the mesh lacks stay zero.
- **Identity**: none (M = 0): the mesh is the identity.
- **Parts**: every triangle is skin (``face`` where the triangle's centre has z > 0, else
  ``head_neck``); eyes, teeth, gums and mouth are empty, so the whole head renders as skin.
- **Landmarks**: the built-in head's 68-point template scaled to this head's bounding box, each
  snapped to the nearest front vertex in (x, y); they place the texture regions.

Bad input (no such file, no faces, a triangle soup or non-manifold junk, an unreadable glTF,
a head size in no known unit) raises :class:`~diffcap.core.errors.InputError` naming the file.
"""
from __future__ import annotations

import base64
import json
import warnings
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from .arkit_csv import ARKIT_SHAPES, arkit_to_ict
from .expressions import ICT_EXPRESSIONS
from .fallback import landmark_template, template_landmarks, xatlas_atlas
from .modelcache import input_key, read_cached, write_cached
from .objio import read_obj, read_vertices

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
USER_VERSION = 1
#: Largest bounding-box side -> unit: (low, high, metres per unit).
UNITS = (("metres", 0.1, 1.0, 1.0), ("centimetres", 10.0, 100.0, 0.01), ("millimetres", 100.0, 1000.0, 0.001))
SPLIT_RAMP_M = 0.02
#: The built-in head's half extents (x, y) the landmark template is drawn for, metres.
_TEMPLATE_HALF = np.array([0.078, 0.105])
_MAX_NON_MANIFOLD = 0.01
_MAX_BOUNDARY = 0.2


def _one_line(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}"


def is_mesh_file(path) -> bool:
    """Whether ``path`` names a mesh file (by suffix) rather than an ICT folder or ``builtin``."""
    return str(path).lower().endswith(MESH_SUFFIXES)


# ---------------------------------------------------------------- names

def shape_targets(name: str) -> list[tuple[str, int]]:
    """ICT shapes a blendshape called ``name`` fills: [(ICT name, side)], side 0 for the whole
    shape, +1 / -1 for the +x / -x half of a one-sided ARKit shape; [] for unknown names."""
    n = name.strip().rsplit(".", 1)[-1].lower()  # "blendShape1.jawOpen" -> "jawopen"
    ict = {e.lower(): e for e in ICT_EXPRESSIONS}
    if n in ict:
        return [(ict[n], 0)]
    arkit = {a.lower(): a for a in ARKIT_SHAPES}
    if n not in arkit:
        return []
    hits = arkit_to_ict(arkit[n], ICT_EXPRESSIONS, "_L")
    if len(hits) == 2:
        return [(hits[0], +1), (hits[1], -1)]
    return [(h, 0) for h in hits]


def _expression_basis(neutral: np.ndarray, shapes: dict, path: Path) -> tuple[np.ndarray, list[str]]:
    """float32 (E, N, 3) ICT-ordered basis from named offsets (N, 3), and the ignored names."""
    basis = np.zeros((len(ICT_EXPRESSIONS), len(neutral), 3), np.float32)
    filled, ignored = {}, []
    ramp = np.clip(0.5 + neutral[:, 0] / SPLIT_RAMP_M, 0.0, 1.0)[:, None]
    for name, delta in shapes.items():
        targets = shape_targets(name)
        if not targets:
            ignored.append(name)
        for ict, side in targets:
            if ict in filled:
                raise InputError(f"{path}: blendshapes {filled[ict]!r} and {name!r} both drive {ict}")
            filled[ict] = name
            w = 1.0 if side == 0 else (ramp if side > 0 else 1.0 - ramp)
            basis[ICT_EXPRESSIONS.index(ict)] = (delta * w).astype(np.float32)
    return basis, sorted(ignored)


# ---------------------------------------------------------------- readers
# Each returns (positions float64 (N, 3), faces int64 (F, 3), uv float64 (T, 2) or None,
# face_uv int64 (F, 3) or None, shapes {name: float64 (N, 3) offsets}) in the file's units.

def _obj_shape_files(path: Path) -> list[Path]:
    return sorted(p for p in path.parent.glob("*.obj") if p != path and shape_targets(p.stem))


def _read_obj_head(path: Path):
    obj = read_obj(path)
    has_uv = len(obj.uv) > 0 and obj.face_uv.min() >= 0
    shapes = {p.stem: read_vertices(p, expect=len(obj.positions)) - obj.positions for p in _obj_shape_files(path)}
    return (obj.positions, obj.faces.astype(np.int64), obj.uv if has_uv else None,
            obj.face_uv.astype(np.int64) if has_uv else None, shapes)


def _read_ply(path: Path):
    import trimesh

    try:
        tm = trimesh.load(path, file_type="ply", process=False, force="mesh")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types on junk; report them in one line
        raise InputError(f"{path}: unreadable PLY ({_one_line(exc)})") from None
    P = np.asarray(getattr(tm, "vertices", np.zeros((0, 3))), np.float64)
    F = np.asarray(getattr(tm, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
    uv = getattr(getattr(tm, "visual", None), "uv", None)
    has_uv = uv is not None and len(uv) == len(P)
    return P, F, np.asarray(uv, np.float64) if has_uv else None, F.copy() if has_uv else None, {}


_GLTF_DTYPE = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_GLTF_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _gltf_buffers(g, path: Path) -> list[bytes]:
    out = []
    for i, b in enumerate(g.buffers):
        if b.uri is None:
            out.append(g.binary_blob() or b"")
        elif b.uri.startswith("data:"):
            out.append(base64.b64decode(b.uri.split(",", 1)[1]))
        else:
            out.append((path.parent / b.uri).read_bytes())
    return out


def _gltf_accessor(g, bufs: list[bytes], index: int) -> np.ndarray:
    """An accessor as float64/int64 (count, components), sparse values applied, normalized
    integers mapped to [0, 1] / [-1, 1]."""
    a = g.accessors[index]
    dt = np.dtype(_GLTF_DTYPE[a.componentType])
    k = _GLTF_NCOMP[a.type]
    out = np.zeros((a.count, k), dt)
    if a.bufferView is not None:
        v = g.bufferViews[a.bufferView]
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        stride = v.byteStride or dt.itemsize * k
        out = np.ndarray((a.count, k), dt, buffer=bufs[v.buffer], offset=start, strides=(stride, dt.itemsize)).copy()
    if a.sparse is not None:
        s = a.sparse
        iv, vv = g.bufferViews[s.indices.bufferView], g.bufferViews[s.values.bufferView]
        idx = np.frombuffer(bufs[iv.buffer], np.dtype(_GLTF_DTYPE[s.indices.componentType]), s.count,
                            (iv.byteOffset or 0) + (s.indices.byteOffset or 0))
        val = np.frombuffer(bufs[vv.buffer], dt, s.count * k, (vv.byteOffset or 0) + (s.values.byteOffset or 0))
        out[idx.astype(np.int64)] = val.reshape(-1, k)
    if dt.kind == "f":
        return out.astype(np.float64)
    if a.normalized:
        return out.astype(np.float64) / np.iinfo(dt).max
    return out.astype(np.int64)


def _node_matrix(node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, np.float64).reshape(4, 4).T  # glTF stores column-major
    T, R, S = np.eye(4), np.eye(4), np.eye(4)
    if node.translation is not None:
        T[:3, 3] = node.translation
    if node.rotation is not None:
        x, y, z, w = node.rotation
        R[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    if node.scale is not None:
        S[:3, :3] = np.diag(node.scale)
    return T @ R @ S


def _gltf_instances(g) -> list[tuple[int, np.ndarray]]:
    """(mesh index, world matrix (4, 4)) of every mesh the default scene places (every mesh,
    untransformed, when the file has no scene)."""
    if not g.scenes:
        return [(i, np.eye(4)) for i in range(len(g.meshes))]
    out = []
    stack = [(n, np.eye(4)) for n in g.scenes[g.scene or 0].nodes]
    while stack:
        n, parent = stack.pop()
        node = g.nodes[n]
        M = parent @ _node_matrix(node)
        if node.mesh is not None:
            out.append((node.mesh, M))
        stack.extend((c, M) for c in (node.children or []))
    return out


def _read_gltf(path: Path):
    import pygltflib

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pygltflib warns about chunks it skips; junk is refused below
            g = pygltflib.GLTF2().load(str(path))
        if g is None:
            raise ValueError("not a glTF file")
        bufs = _gltf_buffers(g, path)
        Ps, Fs, UVs, shapes, off = [], [], [], {}, 0
        for mi, M in _gltf_instances(g):
            mesh = g.meshes[mi]
            mesh_names = list((mesh.extras or {}).get("targetNames", []))
            for prim in mesh.primitives:
                names = mesh_names or list((prim.extras or {}).get("targetNames", []))
                if prim.mode not in (None, 4):
                    raise ValueError(f"primitive mode {prim.mode} (only triangle lists, mode 4, are read)")
                P = _gltf_accessor(g, bufs, prim.attributes.POSITION)
                F = (_gltf_accessor(g, bufs, prim.indices).reshape(-1, 3) if prim.indices is not None
                     else np.arange(len(P)).reshape(-1, 3))
                uv = prim.attributes.TEXCOORD_0
                UVs.append(None if uv is None else _gltf_accessor(g, bufs, uv))
                for k, t in enumerate(prim.targets or []):
                    name = names[k] if k < len(names) else f"target{k}"
                    d = _gltf_accessor(g, bufs, t["POSITION"]) @ M[:3, :3].T if "POSITION" in t else None
                    shapes.setdefault(name, {})[off] = d
                Ps.append(P @ M[:3, :3].T + M[:3, 3])
                Fs.append(F + off)
                off += len(P)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - pygltflib and the accessors raise many types on junk
        raise InputError(f"{path}: unreadable glTF ({_one_line(exc)})") from None
    if not Ps:
        raise InputError(f"{path}: the glTF places no mesh")
    starts = np.cumsum([0] + [len(p) for p in Ps])
    full = {}
    for name, parts in shapes.items():
        d = np.zeros((starts[-1], 3))
        for o, dd in parts.items():
            if dd is not None:
                d[o:o + len(dd)] = dd
        full[name] = d
    has_uv = all(u is not None for u in UVs)
    uv = np.concatenate(UVs) * [1.0, -1.0] + [0.0, 1.0] if has_uv else None  # glTF v points down
    F = np.concatenate(Fs)
    return np.concatenate(Ps), F, uv, F.copy() if has_uv else None, full


def read_head(path: Path):
    """The raw mesh of a head file (see the module docstring); InputError on bad input."""
    if not path.is_file():
        raise InputError(f"{path}: no such mesh file (--model takes an .obj, .ply, .glb or .gltf head, "
                         f"an ICT FaceXModel folder, or builtin)")
    suffix = path.suffix.lower()
    if suffix == ".obj":
        return _read_obj_head(path)
    if suffix == ".ply":
        return _read_ply(path)
    return _read_gltf(path)


# ---------------------------------------------------------------- checks and clean-up

def weld(P: np.ndarray, F: np.ndarray, shapes: dict) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
    """Merge vertices with equal position and equal shape offsets (seam copies), first
    occurrence order kept. Returns (positions, faces, shapes, old -> new vertex id)."""
    key = np.concatenate([P] + [shapes[k] for k in sorted(shapes)], axis=1)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    new = rank[inv.reshape(-1)]
    keep = first[order]
    return P[keep], new[F], {k: v[keep] for k, v in shapes.items()}, new


def check_surface(P: np.ndarray, F: np.ndarray, path: Path) -> None:
    """Refuse what is not a surface: no faces, non-finite or out-of-range data, more than 1 %
    of edges shared by three or more triangles, or more than 20 % of edges open (a soup)."""
    if len(F) == 0:
        raise InputError(f"{path}: the mesh has no faces")
    if not np.isfinite(P).all():
        raise InputError(f"{path}: vertex coordinates hold NaN/Inf")
    if F.min() < 0 or F.max() >= len(P):
        raise InputError(f"{path}: a face index is out of range")
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    non_manifold, boundary = float((count > 2).mean()), float((count == 1).mean())
    if non_manifold > _MAX_NON_MANIFOLD or boundary > _MAX_BOUNDARY:
        raise InputError(f"{path}: not a head surface ({100 * non_manifold:.1f} % of edges non-manifold, "
                         f"{100 * boundary:.1f} % open; at most {100 * _MAX_NON_MANIFOLD:.0f} % and "
                         f"{100 * _MAX_BOUNDARY:.0f} %)")


def unit_scale(P: np.ndarray, path: Path) -> tuple[float, str]:
    """(metres per file unit, unit name) from the largest bounding-box side (:data:`UNITS`)."""
    side = float((P.max(0) - P.min(0)).max())
    for name, lo, hi, scale in UNITS:
        if lo <= side < hi or (name == "millimetres" and side == hi):
            return scale, name
    raise InputError(f"{path}: largest side {side:g} fits no head size in metres (0.1-1), centimetres "
                     f"(10-100) or millimetres (100-1000); rescale the mesh to metres")


# ---------------------------------------------------------------- the model arrays

def _head_files(path: Path) -> list[str]:
    """File names (relative to the head's folder) the model is built from: its cache key."""
    files = [path.name]
    if path.suffix.lower() == ".obj":
        files += [p.name for p in _obj_shape_files(path)]
    elif path.suffix.lower() == ".gltf":
        try:
            doc = json.loads(path.read_text())
            files += [b["uri"] for b in doc.get("buffers", []) if "uri" in b and not b["uri"].startswith("data:")
                      and (path.parent / b["uri"]).is_file()]
        except (ValueError, OSError, TypeError, KeyError, AttributeError):
            pass  # reported as unreadable when the model is built
    return files


def user_mesh_key(path: Path, legacy: bool = False) -> str:
    """Cache key of a head file and the files beside it that it uses (``legacy``:
    :func:`diffcap.performer.modelcache.input_key`)."""
    if not path.is_file():
        read_head(path)  # raises the one-line error
    return input_key(path.parent, _head_files(path), f"diffcap-user-v{USER_VERSION}", legacy)


def build_user_arrays(path: Path, key: str) -> dict:
    """The arrays :func:`diffcap.performer.facemodel.load_face_model` makes a FaceModel from
    (cached under the diffcap cache folder by ``key``)."""
    name = f"user_{key}.npz"
    cached = read_cached(name)
    if cached is not None:
        return cached
    P, F, uv, face_uv, shapes = read_head(path)
    P, F, shapes, _ = weld(np.asarray(P, np.float64), np.asarray(F, np.int64), shapes)
    good = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])
    F = F[good]
    face_uv = face_uv[good] if face_uv is not None else None
    check_surface(P, F, path)
    scale, unit = unit_scale(P, path)
    notes = [f"units: {unit} (largest side {float((P.max(0) - P.min(0)).max()):g})"]
    P = P * scale
    P = P - 0.5 * (P.min(0) + P.max(0))
    if uv is None:
        notes.append("UVs: none in the file, made by xatlas")
    elif not (np.isfinite(uv).all() and uv.min() >= -1e-6 and uv.max() <= 1 + 1e-6):
        notes.append("UVs: the file's leave [0, 1], replaced by xatlas")
        uv = None
    else:
        notes.append("UVs: from the file")
    if uv is None:
        uv, face_uv = xatlas_atlas(P, F)
    basis, ignored = _expression_basis(P, {k: v * scale for k, v in shapes.items()}, path)
    moving = [n for n, b in zip(ICT_EXPRESSIONS, basis) if np.abs(b).max() > 0]
    notes.append(f"expressions: {', '.join(moving) if moving else 'none'}")
    if ignored:
        notes.append(f"ignored shapes: {', '.join(ignored)}")
    arrays = {
        "neutral": P.astype(np.float32), "identity_basis": np.zeros((0, len(P), 3), np.float32),
        "expression_basis": basis, "extra_basis": np.zeros((0, len(P), 3), np.float32),
        "expression_names": np.array(ICT_EXPRESSIONS), "extra_names": np.array([], dtype="<U1"),
        "faces": F.astype(np.int32), "uv": np.clip(uv, 0, 1).astype(np.float32),
        "face_uv": np.asarray(face_uv, np.int32), "landmarks": _landmarks(P), "notes": np.array(notes),
        **{f"part.{k}": v for k, v in _parts(P, F).items()},
    }
    write_cached(name, arrays)
    return arrays


def _landmarks(P: np.ndarray) -> np.ndarray:
    half = 0.5 * (P.max(0) - P.min(0))
    tmpl = landmark_template()
    tmpl[:, :2] *= half[:2] / _TEMPLATE_HALF
    front = np.nonzero(P[:, 2] > 0.2 * half[2])[0]
    return template_landmarks(P, front if len(front) else np.arange(len(P)), tmpl)


def _parts(P: np.ndarray, F: np.ndarray) -> dict:
    front = P[F].mean(1)[:, 2] > 0.0
    empty = np.zeros(0, np.int32)
    parts = {"face": np.nonzero(front)[0], "head_neck": np.nonzero(~front)[0]}
    for p in ("eye_sockets", "sclera", "iris", "teeth", "gums_tongue", "mouth_socket", "lacrimal_fluid",
              "eye_blend", "eye_occlusion", "lashes"):
        parts[p] = empty
    return {k: np.asarray(v, np.int32) for k, v in parts.items()}
