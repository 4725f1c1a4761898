"""Test scenes shared by tests/ and benchmarks/: a UV sphere mesh, and Mitsuba's own ground-truth buffers.

:func:`aov_buffers` renders with Mitsuba's ``aov`` integrator (one ray per pixel centre), an
independent reference for what diffcap computes itself (e.g. normal-map bakes checked against
Mitsuba's ``normalmap``). The caller sets the variant (``mitsuba_env.init("rgb")``).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..core.structures import Mesh


def mitsuba_mesh(mesh: Mesh, name: str = "face", bsdf: dict | None = None, part_names=None):
    """A ``mi.Mesh`` of a :class:`Mesh`, split at UV seams, smooth normals of the unsplit mesh."""
    from ..stage.scene import mesh_object

    P, F, UV, N, _ = mesh.render_arrays(part_names)
    return mesh_object(name, P, F, UV, N, bsdf)


def uv_sphere(radius: float = 0.1, n_lat: int = 48, n_lon: int = 96, center=(0.0, 0.0, 0.0)) -> Mesh:
    """A latitude-longitude sphere :class:`Mesh` with a UV seam at u = 0/1 (welded positions).

    u = longitude / 2 pi (0 at -z, increasing toward +x, so the face side +z sits at u = 0.5),
    v = (latitude + 90 deg) / 180 deg (v = 1 at the north pole +y).
    """
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    # positions: poles welded, seam welded
    pos = [np.array([0.0, -1.0, 0.0])]
    index = {}
    for i in range(1, n_lat):
        for j in range(n_lon):
            index[(i, j)] = len(pos)
            th, ph = lat[i], lon[j]
            pos.append(np.array([np.cos(th) * np.sin(ph) * -1.0 * -1.0, np.sin(th), -np.cos(th) * np.cos(ph)]))
    north = len(pos)
    pos.append(np.array([0.0, 1.0, 0.0]))
    P = np.asarray(pos) * radius + np.asarray(center)
    uv = np.stack(np.meshgrid(lon / (2 * np.pi), (lat + np.pi / 2) / np.pi), -1).reshape(-1, 2)  # (n_lat+1)*(n_lon+1)

    def vid(i, j):
        if i == 0:
            return 0
        if i == n_lat:
            return north
        return index[(i, j % n_lon)]

    def tid(i, j):
        return i * (n_lon + 1) + j

    faces, fuv = [], []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = (i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j)
            # counter-clockwise seen from outside (u increases to the right, v up on the surface)
            for tri in ((a, b, c), (a, c, d)):
                vs = [vid(*t) for t in tri]
                if len(set(vs)) < 3:
                    continue
                faces.append(vs)
                fuv.append([tid(*t) for t in tri])
    F = np.asarray(faces, np.int32)
    # orient outward
    p = P - np.asarray(center)
    fn = np.cross(p[F[:, 1]] - p[F[:, 0]], p[F[:, 2]] - p[F[:, 0]])
    if (np.einsum("ij,ij->i", fn, p[F].mean(1)) < 0).mean() > 0.5:
        F = F[:, ::-1].copy()
        fuv = np.asarray(fuv)[:, ::-1]
    return Mesh(P.astype(np.float32), F, uv.astype(np.float32), np.asarray(fuv, np.int32), {"skin": np.arange(len(F), dtype=np.int32)})


def aov_buffers(camera, shape: dict) -> dict[str, np.ndarray]:
    """Ground-truth buffers from Mitsuba's ``aov`` integrator, one ray through each pixel centre.

    Returns ``{"normal": float32 (H, W, 3) world shading normal, "position": (H, W, 3) metres,
    "uv": (H, W, 2) in the OBJ convention (v up), "mask": float32 (H, W) 1 where the ray hits,
    "albedo": (H, W, 3) the BSDF's diffuse reflectance}``.
    """
    import mitsuba as mi

    from ..stage.scene import sensor_dict

    scene = {"type": "scene", "sensor": sensor_dict(camera, spp=1),
             "integrator": {"type": "aov", "aovs": "nn:sh_normal,pos:position,uv:uv,dd:depth,al:albedo"}}
    # one sample at every pixel centre (stratified, no jitter)
    scene["sensor"]["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    scene.update(shape)
    img = np.array(mi.render(mi.load_dict(scene, optimize=False), spp=1))
    nn, pos, uv, dd, al = img[..., 0:3], img[..., 3:6], img[..., 6:8], img[..., 8], img[..., 9:12]
    mask = (dd > 0).astype(np.float32)
    n = nn / np.maximum(np.linalg.norm(nn, axis=-1, keepdims=True), 1e-12)
    uvo = np.stack([uv[..., 0], 1.0 - uv[..., 1]], -1) * mask[..., None]
    return {"normal": (n * mask[..., None]).astype(np.float32), "position": pos.astype(np.float32),
            "uv": uvo.astype(np.float32), "mask": mask, "albedo": al.astype(np.float32)}


def two_frame_face(fm) -> tuple[np.ndarray, dict, dict]:
    """The geometry tests' and benchmark's performance: identity sample 3 of face model ``fm``,
    frame 0 neutral at the identity pose, frame 1 with jawOpen 0.4 / mouthSmile_L 0.6 /
    browInnerUp_R 0.5 rotated by (8, 4, -3) deg (yxz) and moved (4, -3, 5) mm.

    Returns (identity, weights {frame: float32 (E,) or None}, poses {frame: (R (3, 3), t (3,) metres)});
    frame f's mesh is ``fm.mesh(identity, weights[f], poses[f])``.
    """
    from scipy.spatial.transform import Rotation

    ident = fm.sample_identity(3)
    w = np.zeros(fm.n_expressions, np.float32)
    for name, v in (("jawOpen", 0.4), ("mouthSmile_L", 0.6), ("browInnerUp_R", 0.5)):
        w[fm.expression_index(name)] = v
    poses = {0: (np.eye(3), np.zeros(3)),
             1: (Rotation.from_euler("yxz", [8, 4, -3], degrees=True).as_matrix(), np.array([0.004, -0.003, 0.005]))}
    return ident, {0: None, 1: w}, poses


def aligned_albedo_sequence(size: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Stabilization's truth: a pore-level neutral albedo N float32 (size, size, 3) and aligned
    frames G_t = N * W_t float32 (frames, size, size, 3), W_t a wrinkle shading that changes with t."""


    N = cv2.resize(procedural_albedo(2 * size, 5), (size, size), interpolation=cv2.INTER_AREA)
    yy, xx = np.mgrid[0:size, 0:size] / size
    G = []
    for t in range(frames):
        a = 0.5 + 0.5 * np.sin(t / 2)
        wr = 1 - 0.3 * a * np.exp(-((xx - 0.5) ** 2 + (yy - 0.3) ** 2) / 0.02) * (0.5 + 0.5 * np.cos(40 * yy))
        G.append((N * wr[..., None]).astype(np.float32))
    return N.astype(np.float32), np.stack(G)


def procedural_albedo(size: int, seed: int = 0) -> np.ndarray:
    """Skin-like albedo float32 (size, size, 3), linear RGB, UV image (row 0 at v = 1).

    Multiplicative noise at feature sizes of 1/128 .. 1/8 of the atlas on a base of
    (0.55, 0.38, 0.30); values stay in [0.05, 0.95].
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA1B]))
    log = np.zeros((size, size), np.float64)
    for cells, amp in ((8, 0.25), (32, 0.25), (128, 0.35), (size // 2, 0.2)):
        c = max(2, min(int(cells), size))
        noise = rng.standard_normal((c, c)).astype(np.float32)
        log += amp * cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    base = np.array([0.55, 0.38, 0.30])
    tint = 1.0 + 0.1 * rng.standard_normal(3)
    alb = base * tint * np.exp(log)[..., None]
    return np.clip(alb, 0.05, 0.95).astype(np.float32)
