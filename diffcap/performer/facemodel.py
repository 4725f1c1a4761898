"""The face model: neutral + identity modes x coefficients + expression shapes x weights.

:func:`load_face_model` reads the ICT Face Model (light) from its published folder of OBJ
files, builds the small built-in fallback head (``path="builtin"``, :mod:`.fallback`), or makes
an identity-only model of a user's head mesh (an ``.obj``/``.ply``/``.glb``/``.gltf`` path,
:mod:`.usermesh`). A loaded model is cached as one ``.npz`` under ``$DIFFCAP_CACHE`` (else
``~/.cache/diffcap``, :mod:`.modelcache`), keyed by the input files' sizes, modification times
and a hash of their first and last 64 KiB.

Units and frames (docs/NOTATION.md): ICT centimetres become metres (x 0.01) and the head centre
(the centre of the bounding box of the skin above the chin) is moved to the world origin; the
ICT axes already are the world axes (+y up, +z out of the face, +x to the performer's left).

UVs: ICT stores its parts in UDIM tiles (face in u in [0, 1], back of head / neck / mouth socket
in [1, 2], gums and tongue in [2, 3], teeth in [3, 4], each eye's sclera and iris in [0, 1] again).
The model packs them into one [0, 1] atlas with a fixed affine map per tile (:data:`ATLAS`):
the face keeps a uniform scale 0.75 at the top left, the other tiles get 0.25 (or 0.125) cells
in the right column. Orientation is kept (positive scales), so tangent-space normal maps mean
the same thing before and after packing.
"""
from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.config import PROJECT_ROOT
from ..core.errors import InputError
from ..core.structures import Mesh
from . import fallback, usermesh
from .expressions import ICT_EXPRESSIONS
from .modelcache import cache_dir, input_key, read_cached, write_cached
from .objio import read_obj, read_vertices

__all__ = ["FaceModel", "load_face_model", "model_key", "resolve_model_path", "apply_pose", "ICT_EXPRESSIONS",
           "FACE_UV_BOX", "RENDER_PARTS", "cache_dir"]

ICT_URL = "https://github.com/ICT-VGL/ICT-FaceKit (folder FaceXModel)"
DEFAULT_ICT = PROJECT_ROOT.parent / "shared" / "ict-facekit" / "FaceXModel"
LOADER_VERSION = 3
N_ICT_VERTICES = 26719

#: ICT material -> (scale, u offset, v offset) of the atlas cell its UDIM tile is packed into.
ATLAS = {
    "M_Face": (0.75, 0.0, 0.25),
    "M_BackHead": (0.25, 0.75, 0.75),
    "M_GumsTongue": (0.25, 0.75, 0.5),
    "M_Teeth": (0.25, 0.75, 0.25),
    "M_ScleraLeft": (0.125, 0.75, 0.0),
    "M_ScleraRight": (0.125, 0.75, 0.0),
    "M_IrisLeft": (0.125, 0.875, 0.0),
    "M_IrisRight": (0.125, 0.875, 0.0),
}
#: The face tile's place in the atlas, (u0, v0, u1, v1): geometry maps of the face use it.
FACE_UV_BOX = (0.0, 0.25, 0.75, 1.0)
_DROPPED_CELL = (0.25, 0.0, 0.0)  # lashes, occlusion, lacrimal fluid, eye blend: not rendered

#: ICT vertex ranges (0-indexed, inclusive), from the ICT FaceKit's notes.
MOUTH_SOCKET_VERTS = (11248, 13293)
EYE_SOCKET_VERTS = (13294, 14061)

#: Render parts (every Mesh from a FaceModel has these keys) and the model parts they hold.
RENDER_PARTS = {
    "skin": ("face", "head_neck", "eye_sockets"),
    "eyes": ("sclera", "iris"),
    "teeth": ("teeth",),
    "gums": ("gums_tongue",),
    "mouth": ("mouth_socket",),
}
DROPPED_PARTS = ("lacrimal_fluid", "eye_blend", "eye_occlusion", "lashes")
_MATERIAL_PART = {
    "M_Face": "face", "M_GumsTongue": "gums_tongue", "M_Teeth": "teeth",
    "M_ScleraLeft": "sclera", "M_ScleraRight": "sclera", "M_IrisLeft": "iris", "M_IrisRight": "iris",
    "M_LacrimalFluid": "lacrimal_fluid", "M_EyeBlend": "eye_blend", "M_EyeOcclusion": "eye_occlusion",
    "M_EyeLashes": "lashes",
}


def _rotation_ok(R: np.ndarray) -> bool:
    return R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0


@dataclass(frozen=True)
class FaceModel:
    """A linear face model with a fixed topology (vertex order of the source model).

    Fields:
        name: ``"ict"``, ``"builtin"`` or ``"user"`` (a head mesh file, :mod:`.usermesh`).
        source: the folder, mesh file or ``"builtin"`` it was loaded from.
        neutral: float32 (N, 3), metres, world frame, the generic neutral face.
        identity_basis: float32 (M, N, 3), metres, identity mode i minus the neutral.
        expression_basis: float32 (E, N, 3), metres, expression shape j minus the neutral.
        expression_names: E ARKit-style names with ``_L``/``_R`` (ICT order, fixed).
        faces: int32 (F, 3), triangles of every part (quads split), CCW seen from outside.
        uv: float32 (T, 2), packed atlas UVs in [0, 1] (OBJ convention, v up).
        face_uv: int32 (F, 3), indices into ``uv`` per face corner.
        parts: model part name -> int32 face indices into ``faces`` (face, head_neck,
            mouth_socket, eye_sockets, gums_tongue, teeth, sclera, iris, and the dropped
            lacrimal_fluid, eye_blend, eye_occlusion, lashes).
        landmarks: int32 (68,) vertex ids of the Multi-PIE landmarks (fallback: fewer, -1 padded).
        left_suffix: which suffix (``"_L"`` or ``"_R"``) moves the performer's left side (+x),
            measured on the geometry at load time.
        extra_names / extra_basis: shapes outside ``expression_names`` (ICT: cheekRaiser_L/R,
            PupilDilate_L/R), float32 (X, N, 3).
        notes: how a user mesh was read (units, UV source, expressions found, ignored shapes).
    """

    name: str
    source: str
    neutral: np.ndarray
    identity_basis: np.ndarray
    expression_basis: np.ndarray
    expression_names: tuple
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    parts: dict
    landmarks: np.ndarray
    left_suffix: str = "_L"
    extra_names: tuple = ()
    extra_basis: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3), np.float32))
    notes: tuple = ()

    @property
    def n_identity(self) -> int:
        """M, the number of identity modes."""
        return int(self.identity_basis.shape[0])

    @property
    def n_expressions(self) -> int:
        """E, the number of expression shapes."""
        return len(self.expression_names)

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    def expression_index(self, name: str) -> int:
        """Position of ``name`` in :attr:`expression_names` (KeyError names the valid ones)."""
        try:
            return self.expression_names.index(name)
        except ValueError:
            raise KeyError(f"unknown expression {name!r}; the model has {', '.join(self.expression_names)}") from None

    def sample_identity(self, seed: int, scale: float = 1.0) -> np.ndarray:
        """Seeded identity coefficients float32 (M,), N(0, scale^2) clipped to +-2.5 scale."""
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1D]))
        a = rng.standard_normal(self.n_identity) * scale
        return np.clip(a, -2.5 * scale, 2.5 * scale).astype(np.float32)

    def identity_positions(self, identity: np.ndarray | None) -> np.ndarray:
        """Neutral of identity ``identity`` float32 (M,) (None: the generic neutral): (N, 3) metres."""
        if identity is None:
            return self.neutral.copy()
        a = np.asarray(identity, np.float32).reshape(-1)
        if a.shape != (self.n_identity,):
            raise ValueError(f"identity has shape {a.shape}, expected ({self.n_identity},)")
        return self.neutral + np.tensordot(a, self.identity_basis, axes=1)

    def positions(self, identity: np.ndarray | None, weights: np.ndarray | None) -> np.ndarray:
        """Un-posed vertex positions float32 (N, 3), metres.

        Args:
            identity: float32 (M,) identity coefficients, or None for the generic face.
            weights: float32 (E,) expression weights (nominally in [0, 1]), or None for neutral.
        """
        p = self.identity_positions(identity)
        if weights is not None:
            w = np.asarray(weights, np.float32).reshape(-1)
            if w.shape != (self.n_expressions,):
                raise ValueError(f"weights have shape {w.shape}, expected ({self.n_expressions},)")
            nz = np.nonzero(w)[0]
            if nz.size:
                p = p + np.tensordot(w[nz], self.expression_basis[nz], axes=1)
        return p.astype(np.float32, copy=False)

    @functools.cached_property
    def _render(self):
        keep = np.zeros(len(self.faces), bool)
        for group in RENDER_PARTS.values():
            for p in group:
                keep[self.parts[p]] = True
        sel = np.nonzero(keep)[0]
        remap = -np.ones(len(self.faces), np.int64)
        remap[sel] = np.arange(sel.size)
        parts = {}
        for rname, group in RENDER_PARTS.items():
            parts[rname] = np.sort(np.concatenate([remap[self.parts[p]] for p in group])).astype(np.int32)
        for group in RENDER_PARTS.values():
            for p in group:
                parts.setdefault(p, np.sort(remap[self.parts[p]]).astype(np.int32))
        return self.faces[sel], self.face_uv[sel], parts

    def mesh(self, identity=None, weights=None, pose=None) -> Mesh:
        """The render mesh (lashes, eye occlusion, lacrimal fluid and eye blend dropped).

        Args:
            identity: float32 (M,) or None; weights: float32 (E,) or None.
            pose: None or (R float (3, 3), t float (3,) metres): x_world = R @ x + t, a rigid
                motion about the world origin (the head centre).

        Returns:
            Mesh with positions float32 (N, 3) (all N vertices, model order) and parts
            ``skin``, ``eyes``, ``teeth``, ``gums``, ``mouth`` plus the model parts they hold.
        """
        p = self.positions(identity, weights)
        if pose is not None:
            p = apply_pose(p, pose)
        faces, face_uv, parts = self._render
        return Mesh(p, faces, self.uv, face_uv, parts)

    def neutral_mesh(self, identity=None) -> Mesh:
        """:meth:`mesh` with zero weights and no pose."""
        return self.mesh(identity, None, None)

    def full_mesh(self, identity=None, weights=None) -> Mesh:
        """Every face including the dropped parts, with the model's own part names."""
        return Mesh(self.positions(identity, weights), self.faces, self.uv, self.face_uv, dict(self.parts))

    def part_vertices(self, part: str) -> np.ndarray:
        """Sorted unique vertex ids int64 of a model or render part."""
        if part in RENDER_PARTS:
            return np.unique(np.concatenate([self.part_vertices(p) for p in RENDER_PARTS[part]]))
        return np.unique(self.faces[self.parts[part]])


def apply_pose(positions: np.ndarray, pose) -> np.ndarray:
    """``R @ x + t`` for float (N, 3) positions; pose = (R (3, 3), t (3,))."""
    R, t = pose
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    if not _rotation_ok(R):
        raise ValueError("pose R must be a 3x3 rotation matrix")
    return (positions.astype(np.float64) @ R.T + t).astype(np.float32)


# ---------------------------------------------------------------- ICT loading

def _ict_files(folder: Path) -> tuple[list[str], list[str], list[str]]:
    idx = folder / "vertex_indices.json"
    neutral = folder / "generic_neutral_mesh.obj"
    if not folder.is_dir() or not neutral.is_file() or not idx.is_file():
        raise InputError(f"{folder}: not an ICT Face Model folder (needs generic_neutral_mesh.obj, "
                         f"vertex_indices.json and the shape OBJs); get ICT-FaceKit from {ICT_URL}, "
                         f"set $DIFFCAP_ICT_PATH, use --model builtin, or name a head mesh file (.obj/.ply/.glb/.gltf)")
    try:
        names = json.loads(idx.read_text())["expressions"]
    except (ValueError, KeyError, OSError) as exc:
        raise InputError(f"{idx}: malformed vertex_indices.json ({exc}); get ICT-FaceKit from {ICT_URL}") from None
    if tuple(names) != ICT_EXPRESSIONS:
        raise InputError(f"{idx}: the expression list differs from the ICT Face Model's 53 shapes")
    ids = sorted(p.stem for p in folder.glob("identity[0-9][0-9][0-9].obj"))
    missing = [n for n in names if not (folder / f"{n}.obj").is_file()]
    if missing:
        raise InputError(f"{folder}: missing expression OBJ(s) {', '.join(missing[:5])}"
                         f"{'...' if len(missing) > 5 else ''}; get ICT-FaceKit from {ICT_URL}")
    if not ids:
        raise InputError(f"{folder}: no identityNNN.obj files; get ICT-FaceKit from {ICT_URL}")
    extras = [n for n in ("cheekRaiser_L", "cheekRaiser_R", "PupilDilate_L", "PupilDilate_R")
              if (folder / f"{n}.obj").is_file()]
    return list(names), ids, extras


def _pack_uv(obj, mat_of_face: np.ndarray):
    """Per (material, uv index) pair: one packed atlas UV. Returns uv (T', 2), face_uv (F, 3)."""
    cells = np.array([ATLAS.get(m, _DROPPED_CELL) for m in obj.materials], np.float64)
    key = mat_of_face[:, None].astype(np.int64) * (len(obj.uv) + 1) + obj.face_uv
    uniq, inv = np.unique(key.ravel(), return_inverse=True)
    mat = uniq // (len(obj.uv) + 1)
    tid = uniq % (len(obj.uv) + 1)
    raw = obj.uv[tid]
    local = np.stack([raw[:, 0] - np.floor(np.clip(raw[:, 0], 0, None)), raw[:, 1]], 1)
    local = np.clip(local, 0.0, 1.0)
    s, ou, ov = cells[mat, 0], cells[mat, 1], cells[mat, 2]
    uv = np.stack([ou + s * local[:, 0], ov + s * local[:, 1]], 1)
    return uv.astype(np.float32), inv.reshape(-1, 3).astype(np.int32)


def _ict_parts(obj) -> dict:
    mats = np.array(obj.materials)[obj.material]
    parts: dict[str, list] = {}
    for name in dict.fromkeys(_MATERIAL_PART.values()):
        parts[name] = []
    vmax = obj.faces.max(axis=1)
    vmin = obj.faces.min(axis=1)
    for f in range(len(obj.faces)):
        m = mats[f]
        if m == "M_BackHead":
            if MOUTH_SOCKET_VERTS[0] <= vmax[f] <= MOUTH_SOCKET_VERTS[1] or MOUTH_SOCKET_VERTS[0] <= vmin[f] <= MOUTH_SOCKET_VERTS[1]:
                parts.setdefault("mouth_socket", []).append(f)
            elif vmax[f] >= EYE_SOCKET_VERTS[0]:
                parts.setdefault("eye_sockets", []).append(f)
            else:
                parts.setdefault("head_neck", []).append(f)
        else:
            parts[_MATERIAL_PART[m]].append(f)
    return {k: np.asarray(v, np.int32) for k, v in parts.items()}


def _build_ict(folder: Path) -> dict:
    names, ids, extras = _ict_files(folder)
    obj = read_obj(folder / "generic_neutral_mesh.obj")
    if obj.positions.shape[0] != N_ICT_VERTICES:
        raise InputError(f"{folder / 'generic_neutral_mesh.obj'}: {obj.positions.shape[0]} vertices, "
                         f"expected {N_ICT_VERTICES} (ICT Face Model); get ICT-FaceKit from {ICT_URL}")
    idx = json.loads((folder / "vertex_indices.json").read_text())
    landmarks = np.asarray(idx.get("idx_to_landmark_verts", [-1] * 68), np.int32)
    neutral_cm = obj.positions
    parts = _ict_parts(obj)
    skin = np.unique(obj.faces[np.concatenate([parts["face"], parts["head_neck"]])])
    chin_y = neutral_cm[landmarks[8], 1] if landmarks[8] >= 0 else neutral_cm[skin, 1].min()
    head = skin[neutral_cm[skin, 1] >= chin_y]
    centre = 0.5 * (neutral_cm[head].min(0) + neutral_cm[head].max(0))

    def delta(stem):
        return ((read_vertices(folder / f"{stem}.obj", expect=N_ICT_VERTICES) - neutral_cm) * 0.01).astype(np.float32)

    from ..core.runfolder import progress
    stems = ids + names + extras
    deltas = [delta(s) for s in progress(stems, desc="ICT load", leave=False)]
    uv, face_uv = _pack_uv(obj, obj.material)
    return {
        "neutral": ((neutral_cm - centre) * 0.01).astype(np.float32),
        "identity_basis": np.stack(deltas[:len(ids)]),
        "expression_basis": np.stack(deltas[len(ids):len(ids) + len(names)]),
        "extra_basis": np.stack(deltas[len(ids) + len(names):]) if extras else np.zeros((0, N_ICT_VERTICES, 3), np.float32),
        "expression_names": np.array(names),
        "extra_names": np.array(extras),
        "faces": obj.faces,
        "uv": uv,
        "face_uv": face_uv,
        "landmarks": landmarks,
        "centre_cm": centre,
        **{f"part.{k}": v for k, v in parts.items()},
    }


def _left_suffix(neutral: np.ndarray, names: tuple, basis: np.ndarray) -> str:
    """Which of _L/_R moves +x (the performer's left): compared on eyeBlink, mouthSmile, browDown,
    cheekSquint (shapes that move nothing do not vote; no votes: ``_L``)."""
    votes = 0
    for stem in ("eyeBlink", "mouthSmile", "browDown", "cheekSquint"):
        if f"{stem}_L" in names:
            d = np.linalg.norm(basis[names.index(f"{stem}_L")], axis=1)
            if not d.any():
                continue
            votes += 1 if float((d * (neutral[:, 0] > 0)).sum()) > float((d * (neutral[:, 0] < 0)).sum()) else -1
    return "_L" if votes >= 0 else "_R"


def _from_arrays(a, name: str, source: str) -> FaceModel:
    names = tuple(str(s) for s in a["expression_names"])
    parts = {k[5:]: np.asarray(a[k], np.int32) for k in a if k.startswith("part.")}
    neutral = np.asarray(a["neutral"], np.float32)
    basis = np.asarray(a["expression_basis"], np.float32)
    return FaceModel(name=name, source=source, neutral=neutral,
                     identity_basis=np.asarray(a["identity_basis"], np.float32),
                     expression_basis=basis, expression_names=names,
                     faces=np.asarray(a["faces"], np.int32), uv=np.asarray(a["uv"], np.float32),
                     face_uv=np.asarray(a["face_uv"], np.int32), parts=parts,
                     landmarks=np.asarray(a["landmarks"], np.int32),
                     left_suffix=_left_suffix(neutral, names, basis),
                     extra_names=tuple(str(s) for s in a["extra_names"]),
                     extra_basis=np.asarray(a["extra_basis"], np.float32),
                     notes=tuple(str(s) for s in a.get("notes", ())))


def resolve_model_path(path: str | os.PathLike | None) -> str:
    """``None`` -> ``$DIFFCAP_ICT_PATH`` or the shared ICT folder; ``"builtin"`` stays."""
    if path is None:
        path = os.environ.get("DIFFCAP_ICT_PATH") or str(DEFAULT_ICT)
    return "builtin" if str(path) == "builtin" else str(Path(path).expanduser().resolve())


def _ict_key(folder: Path, legacy: bool = False) -> str:
    names, ids, extras = _ict_files(folder)
    stems = [f"{s}.obj" for s in ids + names + extras] + ["generic_neutral_mesh.obj", "vertex_indices.json"]
    return input_key(folder, stems, f"diffcap-ict-v{LOADER_VERSION}", legacy)


def _ict_arrays(folder: Path, key: str) -> dict:
    name = f"ict_{key}.npz"
    arrays = read_cached(name)
    if arrays is None:
        arrays = _build_ict(folder)
        write_cached(name, arrays)
    return arrays


@functools.lru_cache(maxsize=4)
def _load_cached(path: str, key: str) -> FaceModel:
    if path == "builtin":
        return _from_arrays(fallback.build_fallback_arrays(), "builtin", "builtin")
    if usermesh.is_mesh_file(path):
        return _from_arrays(usermesh.build_user_arrays(Path(path), key), "user", path)
    return _from_arrays(_ict_arrays(Path(path), key), "ict", path)


def model_key(path: str | os.PathLike | None = None, legacy: bool = False) -> str:
    """The cache key (a checksum of the input files' bytes) of the model at ``path`` (``"builtin"``
    for the fallback); ``legacy``: the key of runs written before keys left out file times
    (:func:`diffcap.performer.modelcache.input_key`)."""
    p = resolve_model_path(path)
    if p == "builtin":
        return f"builtin-v{fallback.FALLBACK_VERSION}"
    if usermesh.is_mesh_file(p):
        return usermesh.user_mesh_key(Path(p), legacy)
    return _ict_key(Path(p), legacy)


def load_face_model(path: str | os.PathLike | None = None) -> FaceModel:
    """Load a face model.

    Args:
        path: an ICT ``FaceXModel`` folder; None: ``$DIFFCAP_ICT_PATH``, else
            ``../shared/ict-facekit/FaceXModel`` beside the project root; ``"builtin"``: the
            fallback head (no external files); a head mesh file (:mod:`.usermesh`).

    Raises:
        InputError: the folder or file is missing or malformed; for a folder the message says
            where to get ICT-FaceKit.
    """
    p = resolve_model_path(path)
    return _load_cached(p, model_key(p))
