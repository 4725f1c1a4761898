"""Typed stage boundaries shared by every stage. Notation: docs/NOTATION.md.

World frame: metres, +y up, +z out of the performer's face (the face looks toward +z), +x to
the performer's left; the head centre is near the origin. Texture (UV) images: row 0 is v = 1
(OBJ / OpenGL convention, the image looks upright); pixel (i, j) has its centre at
u = (j + 0.5) / W, v = 1 - (i + 0.5) / H. Estimates and ground truth share these types so that
evaluation is always ``metric(estimate, truth)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh with UVs carried per face corner (vertex order is the model's).

    Fields:
        positions: float32 (N, 3), metres, world frame.
        faces: int32 (F, 3), indices into ``positions``, counter-clockwise seen from outside.
        uv: float32 (T, 2), texture coordinates in [0, 1], OBJ convention (v up).
        face_uv: int32 (F, 3), indices into ``uv`` per face corner.
        parts: part name -> int32 array of face indices (e.g. ``"skin"``, ``"eyes"``).
    """

    positions: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    parts: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        if self.positions.ndim != 2 or self.positions.shape[1] != 3:
            raise ValueError(f"Mesh.positions must be (N, 3), got {self.positions.shape}")
        if self.faces.shape != self.face_uv.shape or self.faces.shape[1:] != (3,):
            raise ValueError(f"Mesh.faces {self.faces.shape} and face_uv {self.face_uv.shape} must both be (F, 3)")

    @property
    def n_vertices(self) -> int:
        return int(self.positions.shape[0])

    def with_positions(self, positions: np.ndarray) -> "Mesh":
        """Same topology, UVs and parts with new vertex positions (N, 3)."""
        if positions.shape != self.positions.shape:
            raise ValueError(f"positions {positions.shape} do not match mesh {self.positions.shape}")
        return Mesh(np.asarray(positions, np.float32), self.faces, self.uv, self.face_uv, self.parts)

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals, float32 (N, 3)."""
        return vertex_normals(self.positions, self.faces)

    def submesh(self, part_names) -> "Mesh":
        """The faces of the named parts (vertex array unchanged, so indices stay valid)."""
        sel = np.concatenate([self.parts[p] for p in part_names]) if part_names else np.arange(len(self.faces))
        sel = np.unique(sel)
        parts = {k: np.nonzero(np.isin(sel, v))[0].astype(np.int32) for k, v in self.parts.items()}
        return Mesh(self.positions, self.faces[sel], self.uv, self.face_uv[sel], parts)

    def render_arrays(self, part_names=None):
        """Split vertices at UV seams for a renderer that needs one UV per vertex.

        Returns:
            (P, Fr, UV, N, vid): positions (M, 3), faces (F', 3) into them, uv (M, 2) in the
            OBJ convention, smooth normals (M, 3) computed on the *unsplit* mesh (no seams in
            shading), and ``vid`` (M,) the original vertex index of each split vertex.
        """
        m = self.submesh(part_names) if part_names else self
        key = m.faces.astype(np.int64) * (int(m.uv.shape[0]) + 1) + m.face_uv
        uniq, inv = np.unique(key.ravel(), return_inverse=True)
        vid = (uniq // (int(m.uv.shape[0]) + 1)).astype(np.int64)
        tid = (uniq % (int(m.uv.shape[0]) + 1)).astype(np.int64)
        normals = vertex_normals(self.positions, m.faces)
        return (self.positions[vid].astype(np.float32), inv.reshape(-1, 3).astype(np.int32),
                m.uv[tid].astype(np.float32), normals[vid].astype(np.float32), vid)


def vertex_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals float32 (N, 3); isolated vertices get (0, 0, 1)."""
    p = positions.astype(np.float64)
    fn = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    n = np.zeros_like(p)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(ln > 0, n / np.maximum(ln, 1e-30), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


@dataclass(frozen=True)
class PBRMaps:
    """Physically-based skin textures in the mesh's UV space (H, W texels).

    Fields:
        albedo: float32 (H, W, 3), diffuse albedo rho_d, linear RGB (sRGB primaries, D65).
        specular: float32 (H, W), specular intensity rho_s (scale of the Fresnel-weighted lobe, ~1 = IOR 1.4 skin).
        roughness: float32 (H, W), GGX alpha.
        normal: float32 (H, W, 3), unit tangent-space normal in [-1, 1], OpenGL (Y+) convention
            (x along +u, y along +v, z out of the surface), as Mitsuba's ``normalmap`` reads it.
    """

    albedo: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    normal: np.ndarray

    def __post_init__(self):
        h, w = self.albedo.shape[:2]
        for name, arr, nd in (("specular", self.specular, 2), ("roughness", self.roughness, 2), ("normal", self.normal, 3)):
            if arr.shape[:2] != (h, w) or arr.ndim != nd:
                raise ValueError(f"PBRMaps.{name} has shape {arr.shape}, expected ({h}, {w}{', 3' if nd == 3 else ''})")

    @property
    def resolution(self) -> tuple[int, int]:
        return self.albedo.shape[:2]
