"""The built-in fallback head: no external files, the same interface as the ICT model.

A procedurally shaped head (an icosphere deformed into a head with nose, eye dents and lips),
two eyeballs, a block of teeth, gums and a mouth socket; one UV atlas for all of it made with
xatlas (:func:`xatlas_atlas`, also used for user meshes without UVs). Expression names are the
ICT's 53; a handful move the geometry (jaw, blinks, smiles, brows, cheek puffs, pucker), the
rest are zero shapes. Four identity modes (width, height, depth, nose). 68 landmarks are the
skin vertices nearest a procedural template, so region-based textures work unchanged.
"""
from __future__ import annotations

import numpy as np

from .expressions import ICT_EXPRESSIONS
from .modelcache import read_cached, write_cached

FALLBACK_VERSION = 1


def xatlas_atlas(positions: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A UV atlas for a mesh without UVs.

    Args:
        positions: float (N, 3); faces: int (F, 3).

    Returns:
        (uv float32 (T, 2) in [0, 1], OBJ convention; face_uv int32 (F, 3)), non-overlapping
        charts packed by xatlas; the vertex order of ``positions`` is untouched.
    """
    import xatlas

    vmap, idx, uvs = xatlas.parametrize(np.ascontiguousarray(positions, np.float32),
                                        np.ascontiguousarray(faces, np.uint32))
    if not np.array_equal(vmap[idx], np.asarray(faces)):
        raise RuntimeError("xatlas changed the face order")
    return uvs.astype(np.float32), idx.astype(np.int32)


def landmark_template() -> np.ndarray:
    """68 template points (metres) on the front of the procedural head, Multi-PIE order."""
    pts = []
    for a in np.linspace(-1, 1, 17):                       # jaw line 0-16 (-x to +x)
        ang = a * 1.15
        pts.append([0.07 * np.sin(ang), -0.055 - 0.035 * np.cos(ang), 0.0])
    for side in (-1, 1):                                    # brows 17-21 (-x), 22-26 (+x)
        xs = np.linspace(0.052, 0.012, 5) if side < 0 else np.linspace(0.012, 0.052, 5)
        for x in xs:
            pts.append([side * x, 0.042 + 0.006 * np.sin(np.pi * (x - 0.012) / 0.04), 0.0])
    for y in np.linspace(0.028, -0.002, 4):                # nose bridge 27-30
        pts.append([0.0, y, 0.0])
    for x in np.linspace(-0.012, 0.012, 5):                # nostrils 31-35
        pts.append([x, -0.012 + 0.002 * abs(x) / 0.012, 0.0])
    for cx in (-0.033, 0.033):                              # eyes 36-41, 42-47 (outer, upper, inner, lower)
        order = [np.pi, 2.3, 0.8, 0.0, -0.8, -2.3] if cx < 0 else [np.pi, 2.3, 0.8, 0.0, -0.8, -2.3]
        for ang in (order if cx < 0 else [0.0, 0.8, 2.3, np.pi, -2.3, -0.8]):
            pts.append([cx + 0.013 * np.cos(ang), 0.02 + 0.006 * np.sin(ang), 0.0])
    for ang in np.linspace(np.pi, -np.pi, 13)[:-1]:        # outer lips 48-59
        pts.append([0.025 * np.cos(ang), -0.042 + 0.009 * np.sin(ang), 0.0])
    for ang in np.linspace(np.pi, -np.pi, 9)[:-1]:         # inner lips 60-67
        pts.append([0.017 * np.cos(ang), -0.042 + 0.003 * np.sin(ang), 0.0])
    return np.asarray(pts, np.float64)


def _gauss(p, c, s):
    return np.exp(-0.5 * ((p - c) ** 2).sum(-1) / s ** 2)


def _head(subdiv: int = 4):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdiv)
    u = ico.vertices.astype(np.float64)
    p = u * np.array([0.078, 0.105, 0.095])
    front = np.clip(u[:, 2], 0, None) ** 2
    p[:, 2] += 0.022 * front * np.exp(-0.5 * ((p[:, 0] / 0.011) ** 2 + ((p[:, 1] + 0.0) / 0.02) ** 2))  # nose
    for cx in (-0.033, 0.033):
        p[:, 2] -= 0.014 * front * np.exp(-0.5 * (((p[:, 0] - cx) / 0.014) ** 2 + ((p[:, 1] - 0.02) / 0.01) ** 2))
    p[:, 2] += 0.006 * front * np.exp(-0.5 * ((p[:, 0] / 0.022) ** 2 + ((p[:, 1] + 0.042) / 0.007) ** 2))  # lips
    return p, ico.faces.astype(np.int64), u


def _assemble(skin_p: np.ndarray, skin_f: np.ndarray):
    """The head's parts in one vertex array: skin, two eyeballs just behind the eye dents, teeth,
    gums and the mouth socket (subdivided boxes).

    Returns (P float64 (N, 3), faces int64 (F, 3), part_of_face int (F,) index into
    skin, eye, eye, teeth, gums_tongue, mouth_socket; eye centres [(3,), (3,)]).
    """
    import trimesh

    parts_p, parts_f = [skin_p], [skin_f]
    off = len(skin_p)
    eye_centres = []
    for cx in (-0.033, 0.033):
        # put the eyeball just behind the dented surface
        near = np.argmin(((skin_p[:, :2] - [cx, 0.02]) ** 2).sum(1) + 1e3 * (skin_p[:, 2] < 0))
        c = np.array([cx, 0.02, skin_p[near, 2] - 0.0085])
        eye_centres.append(c)
        e = trimesh.creation.icosphere(subdivisions=2, radius=0.0125)
        parts_p.append(e.vertices + c)
        parts_f.append(e.faces + off)
        off += len(e.vertices)
    for ext, ctr in (((0.03, 0.012, 0.012), (0, -0.042, 0.065)),      # teeth
                     ((0.026, 0.006, 0.03), (0, -0.052, 0.05)),       # gums_tongue
                     ((0.034, 0.03, 0.04), (0, -0.045, 0.045))):      # mouth_socket
        b = trimesh.creation.box(extents=ext)
        b = b.subdivide().subdivide()
        parts_p.append(b.vertices + np.asarray(ctr))
        parts_f.append(b.faces + off)
        off += len(b.vertices)
    part_of_face = np.concatenate([[i] * len(f) for i, f in enumerate(parts_f)])
    return np.concatenate(parts_p), np.concatenate(parts_f), part_of_face, eye_centres


def _part_faces(P: np.ndarray, Fc: np.ndarray, part_of_face: np.ndarray, eye_centres) -> dict:
    """Model part -> face ids: the skin's front (z > 0) is ``face``, the rest ``head_neck``;
    an eyeball's faces within ~32 degrees of +z about its centre are ``iris``."""
    cen = P[Fc].mean(1)
    skin_faces = np.nonzero(part_of_face == 0)[0]
    is_face = (cen[skin_faces, 2] > 0.0) & (cen[skin_faces, 1] > -0.1)
    eye_faces = np.nonzero(part_of_face == 1)[0].tolist() + np.nonzero(part_of_face == 2)[0].tolist()
    eye_faces = np.asarray(eye_faces)
    iris = np.zeros(len(eye_faces), bool)
    for k, c in enumerate(eye_centres):
        d = cen[eye_faces] - c
        iris |= (part_of_face[eye_faces] == k + 1) & (d[:, 2] / np.linalg.norm(d, axis=1) > 0.85)
    empty = np.zeros(0, np.int32)
    return {
        "face": skin_faces[is_face], "head_neck": skin_faces[~is_face], "eye_sockets": empty,
        "sclera": eye_faces[~iris], "iris": eye_faces[iris],
        "teeth": np.nonzero(part_of_face == 3)[0], "gums_tongue": np.nonzero(part_of_face == 4)[0],
        "mouth_socket": np.nonzero(part_of_face == 5)[0],
        "lacrimal_fluid": empty, "eye_blend": empty, "eye_occlusion": empty, "lashes": empty,
    }


def template_landmarks(positions: np.ndarray, candidates: np.ndarray, template: np.ndarray) -> np.ndarray:
    """int32 (68,) ids among ``candidates`` of the vertices nearest (in x, y) to each point of
    ``template`` float (68, 3): landmarks of a front-facing (+z) face."""
    d = ((positions[candidates, None, :2] - template[None, :, :2]) ** 2).sum(-1)
    return candidates[np.argmin(d, axis=0)].astype(np.int32)


def _expression_basis(P: np.ndarray, n_skin: int, lm: np.ndarray) -> np.ndarray:
    """float32 (E, N, 3) ICT-named shapes: jaw, blinks, squints, smiles, frowns, brows, cheeks,
    pucker move the skin (the jaw also the lower teeth/gums); every other shape is zero."""
    N = len(P)
    basis = np.zeros((len(ICT_EXPRESSIONS), N, 3), np.float32)
    skin_mask = np.zeros(N, bool)
    skin_mask[:n_skin] = True

    def put(name, disp):
        basis[ICT_EXPRESSIONS.index(name)] = disp.astype(np.float32)

    below = np.clip((-0.035 - P[:, 1]) / 0.02, 0, 1) * (P[:, 2] > -0.02)
    lower_inner = np.zeros(N, bool)
    lower_inner[n_skin:] = P[n_skin:, 1] < -0.047
    w_jaw = np.where(skin_mask, below, lower_inner.astype(float))
    ang = np.deg2rad(14.0)
    pivot = np.array([0.0, -0.01, -0.02])
    rel = P - pivot
    rot = np.array([[1, 0, 0], [0, np.cos(ang), np.sin(ang)], [0, -np.sin(ang), np.cos(ang)]])
    put("jawOpen", (rel @ rot.T - rel) * w_jaw[:, None])
    for side, suf in ((1, "_L"), (-1, "_R")):
        eye = np.array([side * 0.033, 0.02, lm[45 if side > 0 else 36, 2]])
        upper = _gauss(P, eye + [0, 0.008, 0.0], 0.008) * skin_mask
        put("eyeBlink" + suf, np.outer(upper, [0, -0.009, 0.002]))
        put("eyeSquint" + suf, np.outer(_gauss(P, eye - [0, 0.012, 0], 0.009) * skin_mask, [0, 0.004, 0]))
        corner = lm[54 if side > 0 else 48]
        g = _gauss(P, corner, 0.012) * skin_mask
        put("mouthSmile" + suf, np.outer(g, [side * 0.006, 0.007, -0.002]))
        put("mouthFrown" + suf, np.outer(g, [side * 0.002, -0.006, 0.0]))
        inner = lm[22 if side > 0 else 21]
        outer = lm[26 if side > 0 else 17]
        put("browInnerUp" + suf, np.outer(_gauss(P, inner, 0.011) * skin_mask, [0, 0.008, 0]))
        put("browOuterUp" + suf, np.outer(_gauss(P, outer, 0.011) * skin_mask, [0, 0.008, 0]))
        put("browDown" + suf, np.outer(_gauss(P, 0.5 * (inner + outer), 0.012) * skin_mask, [-side * 0.002, -0.006, 0]))
        cheek = 0.45 * lm[47 if side > 0 else 40] + 0.3 * lm[13 if side > 0 else 3] + 0.25 * corner
        nrm = P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-9)
        put("cheekPuff" + suf, nrm * (_gauss(P, cheek, 0.015) * skin_mask * 0.008)[:, None])
        put("cheekSquint" + suf, np.outer(_gauss(P, cheek, 0.012) * skin_mask, [0, 0.005, 0.001]))
    mouth = _gauss(P, np.array([0, -0.042, lm[51, 2]]), 0.013) * skin_mask
    put("mouthPucker", (np.array([0, -0.042, 0]) - P) * np.array([0.3, 0.0, 0.0]) * mouth[:, None]
        + np.outer(mouth, [0, 0, 0.008]))
    return basis


def _identity_basis(P: np.ndarray, n_skin: int, lm: np.ndarray) -> np.ndarray:
    """float32 (4, N, 3) identity modes: width, height, depth (scalings) and a longer nose."""
    skin_mask = np.zeros(len(P), bool)
    skin_mask[:n_skin] = True
    idb = np.zeros((4, len(P), 3), np.float32)
    idb[0] = (P * np.array([0.06, 0, 0])).astype(np.float32)
    idb[1] = (P * np.array([0, 0.05, 0])).astype(np.float32)
    idb[2] = (P * np.array([0, 0, 0.05])).astype(np.float32)
    idb[3] = np.outer(_gauss(P, lm[30], 0.012) * skin_mask, [0, 0, 0.004]).astype(np.float32)
    return idb


def build_fallback_arrays() -> dict:
    """The fallback model as the arrays :func:`diffcap.performer.facemodel.load_face_model` reads
    (cached under the diffcap cache folder: xatlas is the slow part)."""
    name = f"builtin_v{FALLBACK_VERSION}.npz"
    cached = read_cached(name)
    if cached is not None:
        return cached
    skin_p, skin_f, _ = _head()
    P, Fc, part_of_face, eye_centres = _assemble(skin_p, skin_f)
    N = len(P)
    uv, face_uv = xatlas_atlas(P, Fc)
    parts = _part_faces(P, Fc, part_of_face, eye_centres)
    front_v = np.arange(len(skin_p))[skin_p[:, 2] > 0.02]
    landmarks = template_landmarks(skin_p, front_v, landmark_template())
    lm = P[landmarks]
    arrays = {
        "neutral": P.astype(np.float32), "identity_basis": _identity_basis(P, len(skin_p), lm),
        "expression_basis": _expression_basis(P, len(skin_p), lm),
        "extra_basis": np.zeros((0, N, 3), np.float32), "expression_names": np.array(ICT_EXPRESSIONS),
        "extra_names": np.array([], dtype="<U1"), "faces": Fc.astype(np.int32), "uv": uv, "face_uv": face_uv,
        "landmarks": landmarks, **{f"part.{k}": np.asarray(v, np.int32) for k, v in parts.items()},
    }
    write_cached(name, arrays)
    return arrays


def mesh_with_atlas(positions: np.ndarray, faces: np.ndarray, parts: dict | None = None):
    """A :class:`~diffcap.core.structures.Mesh` for user geometry without UVs: an xatlas atlas
    (:func:`xatlas_atlas`), vertex order kept; ``parts`` defaults to everything as ``skin``
    (other render parts empty)."""
    from ..core.structures import Mesh

    faces = np.asarray(faces, np.int32)
    uv, fuv = xatlas_atlas(positions, faces)
    if parts is None:
        empty = np.zeros(0, np.int32)
        parts = {"skin": np.arange(len(faces), dtype=np.int32), "eyes": empty, "teeth": empty, "gums": empty,
                 "mouth": empty}
    return Mesh(np.asarray(positions, np.float32), faces, uv, fuv, parts)
