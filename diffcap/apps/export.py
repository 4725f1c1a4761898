"""Exports a DCC tool opens: OBJ, animated glTF 2.0 (.glb), per-frame texture EXRs, preview MP4.

The glTF is one binary ``.glb``: one node per frame, each with its own mesh (POSITION, NORMAL,
TEXCOORD_0; the index and UV accessors are shared), and one animation whose STEP-interpolated
``scale`` channels show node k (scale 1) only during frame k (scale 0 otherwise), the usual way to
carry a per-frame mesh sequence in glTF. trimesh loads it as a scene of F meshes; Blender's glTF
importer plays it as an animation. Units metres, +y up (glTF's convention and diffcap's world
frame). Meshes are split at UV seams (:meth:`diffcap.core.structures.Mesh.render_arrays`), as
glTF and OBJ need one UV per vertex.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np

from ..core import exr
from ..core.atomic import atomic_path, write_bytes
from ..core.errors import InputError
from ..core.structures import Mesh

FLOAT, UINT32 = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


def write_obj(path: Path, mesh: Mesh) -> None:
    """OBJ with UVs (split at seams) and normals via trimesh, written atomically."""
    import trimesh

    P, F, UV, N, _ = mesh.render_arrays()
    tm = trimesh.Trimesh(P, F, vertex_normals=N, visual=trimesh.visual.TextureVisuals(uv=UV), process=False)
    text, _ = trimesh.exchange.obj.export_obj(tm, include_texture=True, include_normals=True, return_texture=True)
    text = "\n".join(ln for ln in text.splitlines() if not ln.startswith(("mtllib", "usemtl"))) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_ply(path: Path, mesh: Mesh) -> None:
    """Binary PLY (template topology, no seams split) via trimesh, written atomically."""
    import trimesh

    with atomic_path(path) as tmp:
        trimesh.Trimesh(mesh.positions, mesh.faces, process=False).export(tmp, file_type="ply")


class _Bin:
    """The .glb binary chunk with its bufferViews and accessors."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, arr: np.ndarray, ctype: int, kind: str, target: int | None = None, minmax: bool = False) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        b = np.ascontiguousarray(arr).tobytes()
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(b)}
        if target:
            view["target"] = target
        self.views.append(view)
        self.data += b
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": int(len(arr)), "type": kind}
        if minmax:
            a2 = np.asarray(arr).reshape(len(arr), -1)
            acc["min"], acc["max"] = a2.min(0).tolist(), a2.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1


def write_glb(path: Path, template: Mesh, frames: np.ndarray, fps: float) -> None:
    """Animated glTF 2.0 binary of a mesh sequence (see module doc).

    Args:
        template: topology and UVs (vertex order of ``frames``).
        frames: float32 (F, N, 3) vertex positions per frame, metres.
        fps: playback rate of the animation.
    """
    frames = np.asarray(frames, np.float32)
    if frames.ndim != 3 or frames.shape[1:] != (template.n_vertices, 3):
        raise ValueError(f"frames must be (F, {template.n_vertices}, 3), got {frames.shape}")
    _, Fr, UV, _, vid = template.render_arrays()
    b = _Bin()
    idx = b.add(Fr.astype(np.uint32).ravel(), UINT32, "SCALAR", ELEMENT_ARRAY_BUFFER)
    uv = UV.copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # glTF: v down
    tex = b.add(uv.astype(np.float32), FLOAT, "VEC2", ARRAY_BUFFER)
    meshes, nodes, channels, samplers = [], [], [], []
    n = len(frames)
    for k, P in enumerate(frames):
        Pk = P[vid]
        Nk = template.with_positions(P).vertex_normals()[vid]
        pos = b.add(Pk, FLOAT, "VEC3", ARRAY_BUFFER, minmax=True)
        nrm = b.add(Nk.astype(np.float32), FLOAT, "VEC3", ARRAY_BUFFER)
        meshes.append({"name": f"frame_{k:06d}", "primitives": [{"attributes": {"POSITION": pos, "NORMAL": nrm, "TEXCOORD_0": tex},
                                                                  "indices": idx, "mode": 4}]})
        nodes.append({"name": f"frame_{k:06d}", "mesh": k, "scale": [1.0, 1.0, 1.0] if k == 0 else [0.0, 0.0, 0.0]})
        times = np.array(([0.0] if k else []) + [k / fps, (k + 1) / fps], np.float32)
        on = np.zeros((len(times), 3), np.float32)
        on[-2] = 1.0
        on[-1] = 1.0 if k == n - 1 else 0.0  # the last frame stays on
        samplers.append({"input": b.add(times, FLOAT, "SCALAR", minmax=True), "output": b.add(on, FLOAT, "VEC3"),
                         "interpolation": "STEP"})
        channels.append({"sampler": k, "target": {"node": k, "path": "scale"}})
    gltf = {"asset": {"version": "2.0", "generator": "diffcap.apps.export"},
            "scene": 0, "scenes": [{"nodes": list(range(n))}], "nodes": nodes, "meshes": meshes,
            "animations": [{"name": "performance", "channels": channels, "samplers": samplers}],
            "buffers": [{"byteLength": len(b.data)}], "bufferViews": b.views, "accessors": b.accessors}
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary = bytes(b.data) + b"\0" * (-len(b.data) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    out = struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
    out += struct.pack("<II", len(binary), 0x004E4942) + binary
    write_bytes(path, out)


def write_texture_set(folder: Path, stack: np.ndarray, wrinkles: np.ndarray, roughness: np.ndarray) -> None:
    """One frame's full-resolution texture set as EXRs (HALF).

    ``textures.exr``: ``albedo`` RGB (linear), ``normal`` XYZ (tangent space, unit, OpenGL Y+),
    ``specular``, ``roughness`` (GGX alpha); ``wrinkles.exr``: the wrinkle maps W apart (the
    same 7 channels, ``albedo``/``normal``/``specular``, as offsets added to the neutral).

    Args:
        stack: float32 (H, W, 7) W + N (normals renormalised); wrinkles: float32 (H, W, 7);
        roughness: float32 (H, W).
    """
    exr.write_exr(folder / "textures.exr", {"albedo": stack[..., :3], "normal": stack[..., 3:6],
                                            "specular": stack[..., 6], "roughness": roughness},
                  half=True, components={"normal": "XYZ"})
    exr.write_exr(folder / "wrinkles.exr", {"albedo": wrinkles[..., :3], "normal": wrinkles[..., 3:6],
                                            "specular": wrinkles[..., 6]}, half=True, components={"normal": "XYZ"})


def write_mp4(path: Path, frames8: list[np.ndarray], fps: float, fourcc: str = "mp4v") -> None:
    """RGB uint8 frames (all the same size) -> MP4 via OpenCV's VideoWriter (``mp4v`` is the
    fourcc this OpenCV build writes; ``avc1``/``H264`` are not available), written atomically."""
    h, w = frames8[0].shape[:2]
    with atomic_path(path) as tmp:
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h))
        if not vw.isOpened():
            raise InputError(f"{path}: OpenCV cannot write {fourcc!r} MP4 here")
        for f in frames8:
            vw.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
        vw.release()
