"""Head mesh files a test builds: an ellipsoid head written as OBJ (+ blendshape OBJs), PLY and
glTF with ARKit-named morph targets, for ``synth performer --model FILE``."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

#: Half extents of the ellipsoid head, metres (about an adult head: 16 x 22 x 19 cm).
HALF = (0.08, 0.11, 0.095)


def ellipsoid_head(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(positions float64 (N, 3) metres, faces int64 (F, 3) CCW from outside) of an ellipsoid
    with a bump of a nose at +z, centred at the origin."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    u = np.asarray(ico.vertices, np.float64)
    p = u * np.asarray(HALF)
    p[:, 2] += 0.02 * np.clip(u[:, 2], 0, None) ** 4 * np.exp(-0.5 * (p[:, 0] ** 2 + p[:, 1] ** 2) / 0.015 ** 2)
    return p, np.asarray(ico.faces, np.int64)


def head_shapes(P: np.ndarray) -> dict[str, np.ndarray]:
    """Two offsets (N, 3) metres: ``jawOpen`` (the lower front moves down) and ``eyeBlinkLeft``
    (a patch at +x above the middle moves down)."""
    front = np.clip(P[:, 2] / HALF[2], 0, None)
    jaw = np.zeros_like(P)
    jaw[:, 1] = -0.008 * front * np.clip(-P[:, 1] / HALF[1], 0, None)
    blink = np.zeros_like(P)
    blink[:, 1] = -0.004 * front * np.exp(-0.5 * ((P[:, 0] - 0.033) ** 2 + (P[:, 1] - 0.02) ** 2) / 0.01 ** 2)
    return {"jawOpen": jaw, "eyeBlinkLeft": blink}


def _obj_text(P: np.ndarray, F: np.ndarray) -> str:
    lines = [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in P]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    return "\n".join(lines) + "\n"


def write_obj_head(folder: Path, centimetres: bool = True) -> Path:
    """``head.obj`` without UVs (in centimetres unless told otherwise) and, beside it, the
    blendshapes ``jawOpen.obj`` (ICT name) and ``eyeBlinkLeft.obj`` (ARKit name)."""
    folder.mkdir(parents=True, exist_ok=True)
    P, F = ellipsoid_head()
    s = 100.0 if centimetres else 1.0
    (folder / "head.obj").write_text(_obj_text(P * s, F))
    for name, d in head_shapes(P).items():
        (folder / f"{name}.obj").write_text(_obj_text((P + d) * s, F))
    return folder / "head.obj"


def _split_at_seams(P: np.ndarray, F: np.ndarray):
    """Per-corner UVs from xatlas as a per-vertex layout (vertices copied at seams, as PLY and
    glTF store them): (positions (V, 3), faces (F, 3), uv (V, 2), original vertex id (V,))."""
    import xatlas

    vmap, idx, uv = xatlas.parametrize(P.astype(np.float32), F.astype(np.uint32))
    return P[vmap], idx.astype(np.int64), uv.astype(np.float64), vmap


def write_ply_head(path: Path) -> Path:
    """A binary PLY head in metres with per-vertex UVs (vertices split at UV seams)."""
    import trimesh

    P, F = ellipsoid_head()
    Ps, Fs, uv, _ = _split_at_seams(P, F)
    tm = trimesh.Trimesh(vertices=Ps, faces=Fs, process=False)
    tm.visual = trimesh.visual.TextureVisuals(uv=uv)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(trimesh.exchange.ply.export_ply(tm, encoding="binary"))
    return path


def write_glb_head(path: Path, with_uv: bool = True) -> Path:
    """A GLB head in metres with the two shapes of :func:`head_shapes` as morph targets named
    (ARKit) ``jawOpen`` and ``eyeBlinkLeft`` in ``extras.targetNames``; UVs split at seams."""
    import pygltflib as G

    P, F = ellipsoid_head()
    shapes = head_shapes(P)
    Ps, Fs, uv, vmap = _split_at_seams(P, F) if with_uv else (P, F, None, np.arange(len(P)))
    blobs = [Ps.astype("<f4"), Fs.astype("<u4").reshape(-1)] + [shapes[k][vmap].astype("<f4") for k in shapes]
    if uv is not None:
        blobs.append((uv * [1.0, -1.0] + [0.0, 1.0]).astype("<f4"))  # glTF v points down
    data, views, accessors = b"", [], []
    for i, b in enumerate(blobs):
        views.append(G.BufferView(buffer=0, byteOffset=len(data), byteLength=b.nbytes))
        is_index = i == 1
        accessors.append(G.Accessor(bufferView=i, componentType=G.UNSIGNED_INT if is_index else G.FLOAT,
                                    count=len(b) if is_index else len(b), type=G.SCALAR if is_index else
                                    (G.VEC2 if b.shape[1] == 2 else G.VEC3),
                                    max=None if is_index or b.shape[1] == 2 else b.max(0).tolist(),
                                    min=None if is_index or b.shape[1] == 2 else b.min(0).tolist()))
        data += b.tobytes()
    attrs = G.Attributes(POSITION=0, TEXCOORD_0=len(blobs) - 1 if uv is not None else None)
    prim = G.Primitive(attributes=attrs, indices=1, targets=[{"POSITION": 2}, {"POSITION": 3}])
    gltf = G.GLTF2(scene=0, scenes=[G.Scene(nodes=[0])], nodes=[G.Node(mesh=0)],
                   meshes=[G.Mesh(primitives=[prim], extras={"targetNames": list(shapes)})],
                   buffers=[G.Buffer(byteLength=len(data))], bufferViews=views, accessors=accessors)
    gltf.set_binary_blob(data)
    path.parent.mkdir(parents=True, exist_ok=True)
    gltf.save_binary(str(path))
    return path


def write_gltf_head(path: Path) -> Path:
    """The head of :func:`write_glb_head` as ``.gltf`` JSON with its buffer in a ``.bin`` beside it."""
    import pygltflib as G

    glb = write_glb_head(path.with_suffix(".glb"))
    g = G.GLTF2().load(str(glb))
    bin_path = path.with_suffix(".bin")
    bin_path.write_bytes(g.binary_blob())
    g.buffers[0].uri = bin_path.name
    g.set_binary_blob(b"")
    path.write_text(g.to_json())
    glb.unlink()
    return path


def write_junk(folder: Path) -> dict[str, Path]:
    """Bad inputs: ``empty.obj`` (vertices, no faces), ``soup.obj`` (unconnected triangles),
    ``fan.obj`` (ten triangles on one edge), ``broken.glb`` (a GLB header and garbage),
    ``broken.gltf`` (JSON that is no glTF)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    out["empty"] = folder / "empty.obj"
    out["empty"].write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.2 0\n")
    rng = np.random.default_rng(0)
    soup = rng.uniform(-0.1, 0.1, (300, 3))
    out["soup"] = folder / "soup.obj"
    out["soup"].write_text(_obj_text(soup, np.arange(300).reshape(-1, 3)))
    ang = np.linspace(0, np.pi, 10, endpoint=False)
    fan = np.concatenate([[[0, 0.1, 0], [0, -0.1, 0]], np.stack([0.1 * np.cos(ang), 0 * ang, 0.1 * np.sin(ang)], 1)])
    out["fan"] = folder / "fan.obj"
    out["fan"].write_text(_obj_text(fan, np.array([[0, 1, k + 2] for k in range(10)])))
    out["broken_glb"] = folder / "broken.glb"
    out["broken_glb"].write_bytes(b"glTF" + struct.pack("<II", 2, 64) + b"\x00" * 20 + b"garbage")
    out["broken_gltf"] = folder / "broken.gltf"
    out["broken_gltf"].write_text(json.dumps({"asset": {"version": "2.0"}, "meshes": [{"primitives": [
        {"attributes": {"POSITION": 7}}]}]}))
    return out
