"""LED visibility cached per mesh vertex for a frame (the fast renderer's ``visibility="frame"``).

The fast renderer's shadow rays (one per pixel sample and LED cluster) dominate a pass. A frame's 38
subframes see the same performer a few milliseconds apart, so its visibility can be computed once:
from every mesh vertex (offset ``eps`` along its normal) one shadow ray to the centre of every LED
cluster (the LEDs of one unit and one polarization group, a few cm apart, 1.6 m away), at one time
of the frame. A pixel sample at any subframe then reads the bits of the three vertices of the
triangle it hits, weighted by its barycentric coordinates on that triangle at the subframe's own
time (the same material point moves with the mesh). The cache is a Lagrangian approximation:
shadows at vertex resolution, from one time; benchmarks/bench_capture.py --frame measures its error
against per-subframe shadow rays and against a high-spp reference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def cluster_ids(dome, leds: np.ndarray) -> np.ndarray:
    """int (L,) global cluster id of each LED index: unit * G + group (G polarization groups)."""
    g = int(dome.led_group.max()) + 1
    return dome.led_unit[leds].astype(np.int64) * g + dome.led_group[leds]


def cluster_centres(dome) -> np.ndarray:
    """float64 (C, 3) mean position of the LEDs of each global cluster id (empty ones: the origin)."""
    ids = cluster_ids(dome, np.arange(dome.n_leds))
    n = int(ids.max()) + 1
    cnt = np.bincount(ids, minlength=n).astype(np.float64)
    out = np.stack([np.bincount(ids, weights=dome.led_pos[:, k], minlength=n) for k in range(3)], axis=1)
    return out / np.maximum(cnt, 1.0)[:, None]


@dataclass
class VertexVisibility:
    """Cluster visibility bits of every vertex of a content's meshes (shapes in content order).

    words: UInt32 (V W,) bit c of word c // 32 of vertex v at v W + c // 32: cluster c is visible.
    W: words per vertex; faces: UInt32 (3 F,) global vertex ids of every triangle (shapes concatenated);
    face_base: UInt32 (S,) first global face of each shape; n_clusters: C.
    """

    words: object
    W: int
    faces: object
    face_base: object
    n_clusters: int


def mesh_arrays(content):
    """(positions float64 (V, 3), normals float64 (V, 3), global faces int64 (F, 3), face_base (S,), vert_base (S,))
    of a content whose shapes are all meshes; None if one is not."""
    if any(s.positions is None for s in content.shapes):
        return None
    P = np.concatenate([np.asarray(s.positions, np.float64) for s in content.shapes])
    N = np.concatenate([np.asarray(s.normals, np.float64) for s in content.shapes])
    nv = np.cumsum([0] + [len(s.positions) for s in content.shapes])
    nf = np.cumsum([0] + [len(s.faces) for s in content.shapes])
    F = np.concatenate([np.asarray(s.faces, np.int64) + nv[i] for i, s in enumerate(content.shapes)])
    return P, N, F, nf[:-1], nv[:-1]


def build(mi, dr, scene, content, dome, *, eps: float = 2e-4, block: int = 16) -> VertexVisibility | None:
    """Visibility of every cluster centre from every vertex of ``content`` in ``scene`` (which must
    hold that content); None when a shape is not a mesh."""
    arrs = mesh_arrays(content)
    if arrs is None:
        return None
    P, N, F, face_base, _ = arrs
    Q = cluster_centres(dome)
    V, C = len(P), len(Q)
    W = -(-C // 32)
    bits = np.zeros((V, W * 32), bool)
    o = P + eps * N
    for c0 in range(0, C, block):
        c1 = min(C, c0 + block)
        dv = (Q[None, c0:c1] - o[:, None]).reshape(-1, 3)          # (V * b, 3) vertex-major
        dist = np.linalg.norm(dv, axis=1)
        d = dv / dist[:, None]
        facing = np.einsum("vbk,vk->vb", d.reshape(V, c1 - c0, 3), N).reshape(-1) > 0.0
        oo = np.repeat(o, c1 - c0, axis=0)
        f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
        ray = mi.Ray3f(mi.Point3f(f32(oo[:, 0]), f32(oo[:, 1]), f32(oo[:, 2])),
                       mi.Vector3f(f32(d[:, 0]), f32(d[:, 1]), f32(d[:, 2])))
        ray.maxt = mi.Float(f32(dist * (1.0 - 1e-4)))
        act = mi.Bool(facing)
        vis = act & ~scene.ray_test(ray, act)
        bits[:, c0:c1] = np.asarray(vis, bool).reshape(V, c1 - c0)
    words = np.packbits(bits, axis=1, bitorder="little").view(np.uint32)  # (V, W): bit c of word c // 32
    return VertexVisibility(mi.UInt32(np.ascontiguousarray(words.reshape(-1))), W,
                            mi.UInt32(np.ascontiguousarray(F.reshape(-1).astype(np.uint32))),
                            mi.UInt32(face_base.astype(np.uint32)), C)


def lookup(mi, dr, vv: VertexVisibility, vpos, shape, prim, p, cluster, active):
    """Float visibility in [0, 1] of global ``cluster`` (UInt32) at hit point ``p`` (Point3f) on triangle
    ``prim`` (UInt32, within shape index ``shape``), from the bits of the triangle's vertices weighted by
    the barycentric coordinates of ``p`` on it, the vertices at ``vpos`` (Point3f, global vertex order)."""
    f = dr.gather(mi.UInt32, vv.face_base, shape, active) + prim
    ids = [dr.gather(mi.UInt32, vv.faces, 3 * f + k, active) for k in range(3)]
    p0, p1, p2 = (dr.gather(mi.Point3f, vpos, i, active) for i in ids)
    e1, e2, ep = p1 - p0, p2 - p0, p - p0
    d11, d12, d22 = dr.dot(e1, e1), dr.dot(e1, e2), dr.dot(e2, e2)
    dp1, dp2 = dr.dot(ep, e1), dr.dot(ep, e2)
    den = dr.maximum(d11 * d22 - d12 * d12, 1e-30)
    b1 = dr.clip((d22 * dp1 - d12 * dp2) / den, 0.0, 1.0)
    b2 = dr.clip((d11 * dp2 - d12 * dp1) / den, 0.0, 1.0)
    b0 = dr.maximum(1.0 - b1 - b2, 0.0)
    word, bit = cluster // 32, cluster % 32
    out = mi.Float(0.0)
    for b, i in zip((b0, b1, b2), ids):
        w = dr.gather(mi.UInt32, vv.words, i * vv.W + word, active)
        out += b * mi.Float((w >> bit) & 1)
    return out / dr.maximum(b0 + b1 + b2, 1e-12)
