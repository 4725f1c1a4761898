"""A simple shaded preview render (orthographic, front view, Lambert + albedo texture) in numpy."""
from __future__ import annotations

import numpy as np

from ..core.preview import linear_to_srgb8
from ..core.structures import Mesh
from .geomap import sample_map
from .raster import rasterize

PREVIEW_PARTS = ("skin", "eyes", "teeth", "gums")
_PART_COLOUR = {"eyes": (0.75, 0.72, 0.7), "teeth": (0.8, 0.78, 0.7), "gums": (0.5, 0.15, 0.15)}


def shaded(mesh: Mesh, albedo: np.ndarray | None, size: int = 192, half_extent: float = 0.13,
           light=(0.35, 0.45, 1.0)) -> np.ndarray:
    """uint8 (size, size, 3) sRGB image of ``mesh`` seen from +z (orthographic, +-half_extent m).

    The skin takes ``albedo`` (float32 (H, W, 3) linear, or grey if None) via its UVs; other
    parts get constant colours; a directional light plus 15% ambient shade it.
    """
    parts = [p for p in PREVIEW_PARTS if p in mesh.parts and len(mesh.parts[p])]
    sel = np.concatenate([mesh.parts[p] for p in parts])
    col_of_face = np.zeros((len(sel), 3), np.float32)
    is_skin = np.zeros(len(sel), bool)
    o = 0
    for p in parts:
        n = len(mesh.parts[p])
        if p == "skin":
            is_skin[o:o + n] = True
        else:
            col_of_face[o:o + n] = _PART_COLOUR.get(p, (0.5, 0.5, 0.5))
        o += n
    P = mesh.positions.astype(np.float64)
    f = mesh.faces[sel]
    xy = np.stack([(P[:, 0] / half_extent * 0.5 + 0.5) * size - 0.5,
                   (0.5 - P[:, 1] / half_extent * 0.5) * size - 0.5], -1)
    # the head centre is at the origin and the face +-0.11 m tall: shift up slightly
    xy[:, 1] += 0.02 / half_extent * 0.5 * size
    r = rasterize(xy[f], size, size, depth=P[f][:, :, 2])
    n = mesh.vertex_normals()
    nrm = r.interpolate(n[f])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-9)
    L = np.asarray(light, np.float64)
    L /= np.linalg.norm(L)
    lam = np.clip(nrm @ L.astype(np.float32), 0, 1) * 0.85 + 0.15
    m = r.mask
    colour = np.zeros((size, size, 3), np.float32)
    tri = r.tri[m]
    base = col_of_face[tri]
    if albedo is not None:
        uvs = r.interpolate(mesh.uv[mesh.face_uv[sel]])[m]
        tex = sample_map(albedo, uvs)
        base = np.where(is_skin[tri][:, None], tex, base)
    else:
        base = np.where(is_skin[tri][:, None], 0.5, base)
    colour[m] = base * lam[m][:, None]
    img = linear_to_srgb8(colour, 1.3)
    img[~m] = 30
    return img
