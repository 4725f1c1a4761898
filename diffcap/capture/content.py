"""What stands in the dome: shapes with materials, as plain arrays, turned into Mitsuba shapes.

A :class:`SceneContent` is variant-free data; :func:`shape_entries` builds the Mitsuba objects
for whichever variant is active (the fast renderer runs in an RGB variant, the reference in a
polarized one). Meshes carry per-vertex UVs already split at seams (``Mesh.render_arrays``)
in the OBJ convention; Mitsuba receives (u, 1 - v) (docs/NOTATION.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from ..core.errors import InputError
from ..core.structures import Mesh, PBRMaps, vertex_normals
from .materials import SurfaceMaterial, bsdf_dict, part_materials

#: The performer's render parts (``Mesh.parts`` keys), each its own shape and material.
RENDER_PARTS = ("skin", "eyes", "teeth", "gums", "mouth")


@dataclass(frozen=True)
class ShapeSpec:
    """One shape.

    Fields:
        name: Mitsuba id (unique in the scene), e.g. ``"skin"``.
        material: its :class:`SurfaceMaterial`.
        positions: float32 (M, 3) vertex positions, metres, world frame (None for a sphere).
        faces: int32 (F, 3) triangles into ``positions``.
        uv: float32 (M, 2) per-vertex UVs, OBJ convention (v up).
        normals: float32 (M, 3) smooth unit vertex normals.
        sphere: (cx, cy, cz, radius) for an analytic sphere instead of a mesh.
    """

    name: str
    material: SurfaceMaterial
    positions: np.ndarray | None = None
    faces: np.ndarray | None = None
    uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    sphere: tuple[float, float, float, float] | None = None

    def __post_init__(self):
        if (self.sphere is None) == (self.positions is None):
            raise ValueError(f"shape {self.name!r}: give either a mesh or a sphere")
        if self.positions is not None:
            m = len(self.positions)
            for nm in ("uv", "normals"):
                a = getattr(self, nm)
                if a is None or len(a) != m:
                    raise ValueError(f"shape {self.name!r}: {nm} must have {m} rows")
            if not np.isfinite(self.positions).all() or not np.isfinite(self.normals).all():
                raise InputError(f"shape {self.name!r}: NaN/Inf in vertex positions or normals")


@dataclass(frozen=True)
class SceneContent:
    """The shapes of a scene at one instant."""

    shapes: tuple[ShapeSpec, ...]

    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.shapes)

    def same_topology(self, other: "SceneContent") -> bool:
        """True if ``other`` differs only by vertex positions/normals (cheap scene update)."""
        if self.names() != other.names():
            return False
        for a, b in zip(self.shapes, other.shapes):
            if a.material is not b.material or (a.sphere is None) != (b.sphere is None):
                return False
            if a.sphere is not None:
                if a.sphere != b.sphere:
                    return False
            elif a.faces is not b.faces and (a.faces.shape != b.faces.shape or not np.array_equal(a.faces, b.faces)):
                return False
        return True


#: A static content, or the performer at any time t (seconds): ``t -> SceneContent``.
ContentSource = Union[SceneContent, Callable[[float], SceneContent]]


def content_at(source: ContentSource, t: float) -> SceneContent:
    """The content of ``source`` at time ``t``."""
    return source if isinstance(source, SceneContent) else source(float(t))


def sphere_content(material: SurfaceMaterial, radius: float = 0.1, center=(0.0, 0.0, 0.0),
                   name: str = "sphere") -> SceneContent:
    """One analytic sphere (Mitsuba ``sphere``; its own UV parameterization)."""
    c = [float(x) for x in center]
    return SceneContent((ShapeSpec(name, material, sphere=(c[0], c[1], c[2], float(radius))),))


def mesh_content(mesh: Mesh, materials: dict[str, SurfaceMaterial] | SurfaceMaterial,
                 parts=None) -> SceneContent:
    """One shape per part of ``mesh`` (or the whole mesh as ``"mesh"`` when it has no parts).

    Args:
        mesh: a posed world-space :class:`~diffcap.core.structures.Mesh`.
        materials: part name -> material, or one material for every part.
        parts: which parts to include (default: every part that has a material and faces).
    """
    if isinstance(materials, SurfaceMaterial):
        names = list(parts or mesh.parts or ["mesh"])
        materials = {n: materials for n in names}
    if not mesh.parts:
        P, F, UV, N, _ = mesh.render_arrays(None)
        return SceneContent((ShapeSpec("mesh", materials.get("mesh", next(iter(materials.values()))), P, F, UV, N),))
    names = [p for p in (parts or mesh.parts) if p in materials and len(mesh.parts.get(p, ())) > 0]
    shapes = []
    for p in names:
        P, F, UV, N = _split(mesh, p)
        shapes.append(ShapeSpec(p, materials[p], P, F, UV, N))
    return SceneContent(tuple(shapes))


_SPLITS: dict = {}


def _split(mesh: Mesh, part: str):
    """``mesh.render_arrays([part])`` with the topology-only half cached per (faces, uv, part).

    A moving performer keeps its face/UV arrays, so later times only gather positions and
    recompute smooth normals (the arrays are identical to ``render_arrays``'s).
    """
    key = (id(mesh.faces), id(mesh.face_uv), id(mesh.uv), part)
    hit = _SPLITS.get(key)
    if hit is not None and hit[0] is mesh.faces and hit[1] is mesh.face_uv and hit[2] is mesh.uv:
        _, _, _, F, UV, vid, part_faces, acc = hit
        N = _vertex_normals(mesh.positions, part_faces, acc)
        return mesh.positions[vid].astype(np.float32), F, UV, N[vid].astype(np.float32)
    P, F, UV, N, vid = mesh.render_arrays([part])
    if len(_SPLITS) > 64:
        _SPLITS.clear()
    part_faces = mesh.faces[np.unique(mesh.parts[part])]
    _SPLITS[key] = (mesh.faces, mesh.face_uv, mesh.uv, F, UV, vid, part_faces,
                    _corner_sum(part_faces, len(mesh.positions)))
    return P, F, UV, N


def _corner_sum(faces: np.ndarray, n_vertices: int):
    """Sparse (V, 3 F) matrix of ones that sums per-corner values onto vertices: column k F + f is
    corner k of face f, so each vertex sums its corners in the order of ``np.add.at`` over k, then f."""
    from scipy.sparse import csr_matrix

    nf = len(faces)
    rows = np.concatenate([faces[:, k] for k in range(3)])
    return csr_matrix((np.ones(3 * nf), (rows, np.arange(3 * nf))), shape=(n_vertices, 3 * nf))


def _vertex_normals(positions: np.ndarray, faces: np.ndarray, acc) -> np.ndarray:
    """:func:`~diffcap.core.structures.vertex_normals` with the corner sums of ``acc`` (:func:`_corner_sum`)."""
    p = positions.astype(np.float64)
    fn = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    n = acc @ np.concatenate([fn, fn, fn])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(ln > 0, n / np.maximum(ln, 1e-30), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def performer_source(run, maps: PBRMaps | None = None, frame: int = 0) -> Callable[[float], SceneContent]:
    """Content source of a performer run (``diffcap.performer`` ``PerformerRun``): mesh at any time.

    Materials come from ``maps`` (default: the run's maps of ``frame``) through
    :func:`~diffcap.capture.materials.part_materials`; they are built once and shared by every
    time, so consecutive times update the scene cheaply.
    """
    maps = maps if maps is not None else run.maps(frame)
    mats = None

    def at(t: float) -> SceneContent:
        nonlocal mats
        mesh = run.mesh_at(t)
        if mats is None:
            mats = part_materials(maps, RENDER_PARTS)
        return mesh_content(mesh, mats, parts=[p for p in RENDER_PARTS if p in mesh.parts])

    return at


def _mesh_object(spec: ShapeSpec, bsdf):
    from ..stage.scene import mesh_object

    return mesh_object(spec.name, spec.positions, spec.faces, spec.uv, spec.normals, bsdf)


def shape_entries(content: SceneContent, *, with_bsdf: bool = True, normalmap_plugin: str = "normalmap") -> dict:
    """Scene-dict entries ``{name: Mitsuba shape}`` for the active variant.

    ``with_bsdf=False`` gives every shape a plain ``diffuse`` BSDF (the fast renderer shades
    from its own material tables and only needs geometry); ``normalmap_plugin`` as in
    :func:`~diffcap.capture.materials.bsdf_dict`.
    """
    import mitsuba as mi

    out = {}
    for s in content.shapes:
        bdict = bsdf_dict(s.material, normalmap_plugin) if with_bsdf else {"type": "diffuse"}
        if s.sphere is not None:
            cx, cy, cz, r = s.sphere
            out[s.name] = {"type": "sphere", "center": [cx, cy, cz], "radius": r, "bsdf": bdict}
        else:
            out[s.name] = _mesh_object(s, mi.load_dict(bdict))
    return out


def update_positions(params, content: SceneContent) -> None:
    """Write new vertex positions/normals of ``content`` into ``mi.traverse(scene)`` params."""
    import drjit as dr
    import mitsuba as mi

    for s in content.shapes:
        if s.positions is None:
            continue
        params[f"{s.name}.vertex_positions"] = dr.ravel(mi.Point3f(np.ascontiguousarray(s.positions, np.float32).T))
        params[f"{s.name}.vertex_normals"] = dr.ravel(mi.Normal3f(np.ascontiguousarray(s.normals, np.float32).T))
    params.update()
