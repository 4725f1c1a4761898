"""Face model: ICT load (counts, vertex order, units/frame, parts), linearity, cache, errors,
and the built-in fallback head's xatlas atlas."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from diffcap.core.errors import InputError
from diffcap.performer import facemodel as fm
from diffcap.performer.fallback import xatlas_atlas
from diffcap.performer.raster import coverage_count, uv_to_pixel

ICT = fm.DEFAULT_ICT


@pytest.fixture(scope="module")
def ict(ict_model):
    return ict_model


@pytest.fixture(scope="module")
def builtin():
    return fm.load_face_model("builtin")


def _obj_v_lines(path: Path, idx):
    """Independent slow reference: the idx-th 'v' lines parsed with plain Python."""
    out, k = {}, 0
    want = set(idx)
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                if k in want:
                    out[k] = [float(x) for x in line.split()[1:4]]
                k += 1
    return np.array([out[i] for i in idx]), k


def test_ict_counts_and_vertex_order(ict):
    assert ict.n_vertices == 26719 and ict.n_identity == 20 and ict.n_expressions == 53
    assert ict.expression_names == fm.ICT_EXPRESSIONS
    assert ict.expression_names[0] == "browDown_L" and ict.expression_names[-1] == "noseSneer_R"
    # all quads split: 25,836 quads and 548 triangles in the OBJ -> 52,220 triangles
    assert ict.faces.shape == (52220, 3)
    idx = [0, 1, 9408, 17039, 21451, 26718]
    ref, n = _obj_v_lines(ICT / "generic_neutral_mesh.obj", idx)
    assert n == 26719
    centre = (ref[0] * 0.01 - ict.neutral[0])  # the one translation applied to every vertex
    np.testing.assert_allclose(ict.neutral[idx], ref * 0.01 - centre, atol=1e-6)
    jaw, _ = _obj_v_lines(ICT / "jawOpen.obj", idx)
    np.testing.assert_allclose(ict.expression_basis[ict.expression_index("jawOpen")][idx], (jaw - ref) * 0.01, atol=1e-6)
    idv, _ = _obj_v_lines(ICT / "identity007.obj", idx)
    np.testing.assert_allclose(ict.identity_basis[7][idx], (idv - ref) * 0.01, atol=1e-6)


def test_ict_world_frame_and_parts(ict):
    mesh = ict.neutral_mesh()
    for p in ("skin", "eyes", "teeth", "gums", "mouth"):
        assert len(mesh.parts[p]) > 0
    assert len(mesh.faces) == sum(len(ict.parts[p]) for g in fm.RENDER_PARTS.values() for p in g)
    lashes = ict.faces[ict.parts["lashes"]]
    assert not np.isin(lashes.min(1), mesh.faces.ravel()).any()  # lash vertices not referenced
    # metres, head centre at the origin: head-above-chin bbox centred, ~25 cm wide
    skin_v = ict.part_vertices("skin")
    p = ict.neutral[skin_v]
    head = p[p[:, 1] >= ict.neutral[ict.landmarks[8], 1]]
    np.testing.assert_allclose(0.5 * (head.min(0) + head.max(0)), 0, atol=1e-6)
    assert 0.2 < p[:, 0].max() - p[:, 0].min() < 0.3
    # the face looks toward +z: nose tip in front, outward normals (CCW) on the front face
    assert ict.neutral[ict.landmarks[30], 2] > 0.09
    n = mesh.vertex_normals()[ict.part_vertices("face")]
    front = ict.neutral[ict.part_vertices("face"), 2] > 0.05
    assert n[front, 2].mean() > 0.4
    # UVs packed into [0, 1]; skin charts do not overlap
    assert mesh.uv.min() >= 0 and mesh.uv.max() <= 1
    sk = mesh.parts["skin"]
    c = coverage_count(uv_to_pixel(mesh.uv[mesh.face_uv[sk]].astype(float), 512, 512), 512, 512)
    assert c.max() == 1


def test_left_side_is_plus_x(ict):
    assert ict.left_suffix == "_L"
    d = np.linalg.norm(ict.expression_basis[ict.expression_index("eyeBlink_L")], axis=1)
    moving = d > 0.5 * d.max()
    assert (ict.neutral[moving, 0] > 0).all()


def test_linearity(ict):
    rng = np.random.default_rng(0)
    E, M = ict.n_expressions, ict.n_identity
    zero = np.zeros(E, np.float32)
    np.testing.assert_array_equal(ict.positions(np.zeros(M, np.float32), zero), ict.neutral)
    a, b = zero.copy(), zero.copy()
    a[ict.expression_index("jawOpen")] = 0.7
    b[ict.expression_index("mouthSmile_L")] = 0.4
    ident = rng.standard_normal(M).astype(np.float32)
    base = ict.positions(ident, zero)
    sum_ab = ict.positions(ident, a + b) - base
    np.testing.assert_allclose(sum_ab, (ict.positions(ident, a) - base) + (ict.positions(ident, b) - base), atol=2e-6)
    np.testing.assert_allclose(ict.positions(ident, zero) - ict.neutral,
                               np.tensordot(ident, ict.identity_basis, 1), atol=2e-6)
    R = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    t = np.array([0.01, -0.02, 0.03])
    posed = ict.mesh(ident, a, (R, t)).positions
    np.testing.assert_allclose(posed, ict.positions(ident, a) @ R.T + t, atol=1e-6)


def test_cache_roundtrip_and_key(tmp_path, monkeypatch, ict_model):
    # a model folder of symlinks with one real (touchable) file
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    for p in ICT.iterdir():
        (folder / p.name).symlink_to(p)
    (folder / "vertex_indices.json").unlink()
    shutil.copy(ICT / "vertex_indices.json", folder / "vertex_indices.json")
    monkeypatch.setenv("DIFFCAP_CACHE", str(tmp_path / "cache"))
    k1 = fm.model_key(folder)
    cold = fm.load_face_model(folder)                 # cold: parses ~78 OBJs, writes the cache
    files = list((tmp_path / "cache").glob("ict_*.npz"))
    assert [f.name for f in files] == [f"ict_{k1}.npz"]
    fm._load_cached.cache_clear()
    warm = fm.load_face_model(folder)                 # from the npz
    np.testing.assert_array_equal(cold.expression_basis, warm.expression_basis)
    np.testing.assert_array_equal(cold.uv, warm.uv)
    # the key is the files' bytes, not their times: a re-copied model (new mtimes) keeps it, and so
    # can open the performer runs written with it; an edit that keeps the size does not
    vi = folder / "vertex_indices.json"
    st = os.stat(vi)
    os.utime(vi, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert fm.model_key(folder) == k1
    assert fm.model_key(folder, legacy=True) != fm.model_key(folder)
    raw = bytearray(vi.read_bytes())
    mid = len(raw) // 2
    raw[mid] = ord("1") if raw[mid] != ord("1") else ord("2")  # past the first and last 64 KiB the old key read
    vi.write_bytes(bytes(raw))
    assert os.stat(vi).st_size == st.st_size and fm.model_key(folder) != k1


def test_missing_and_malformed_model(tmp_path, ict_model):
    with pytest.raises(InputError, match="ICT-FaceKit"):
        fm.load_face_model(tmp_path / "nowhere")
    folder = tmp_path / "bad"
    folder.mkdir()
    for p in ICT.iterdir():
        (folder / p.name).symlink_to(p)
    (folder / "jawOpen.obj").unlink()
    with pytest.raises(InputError, match="jawOpen"):
        fm.load_face_model(folder)
    shutil.copy(ICT / "jawOpen.obj", folder / "jawOpen.obj")
    (folder / "identity000.obj").unlink()
    (folder / "identity000.obj").write_text("v 1 2 3\nv 4 5 six\n")  # parsed first: fails fast
    with pytest.raises(InputError, match="identity000.obj"):
        fm.load_face_model(folder)


def test_builtin_fallback(builtin, ict):
    assert builtin.expression_names == ict.expression_names
    mesh = builtin.mesh(builtin.sample_identity(1), np.zeros(53, np.float32))
    for p in ("skin", "eyes", "teeth", "gums", "mouth"):
        assert p in mesh.parts and len(mesh.parts[p]) > 0
    moving = [n for n in builtin.expression_names if np.abs(builtin.expression_basis[builtin.expression_index(n)]).max() > 0]
    assert {"jawOpen", "eyeBlink_L", "mouthSmile_R", "browInnerUp_L"} <= set(moving)
    assert builtin.left_suffix == "_L"
    # one xatlas atlas for every part, no overlapping charts
    c = coverage_count(uv_to_pixel(builtin.uv[builtin.face_uv].astype(float), 1024, 1024), 1024, 1024)
    assert c.max() == 1
    # the overlap detector does detect an overlap
    tri = builtin.uv[builtin.face_uv[:1]].astype(float)
    assert coverage_count(uv_to_pixel(np.concatenate([tri, tri]), 1024, 1024), 1024, 1024).max() == 2


def test_xatlas_for_user_mesh():
    import trimesh

    from diffcap.performer.fallback import mesh_with_atlas

    m = trimesh.creation.torus(0.05, 0.02)
    mesh = mesh_with_atlas(m.vertices, m.faces)
    np.testing.assert_array_equal(mesh.positions, m.vertices.astype(np.float32))
    uv, fuv = mesh.uv, mesh.face_uv
    assert fuv.shape == m.faces.shape and uv.min() >= 0 and uv.max() <= 1
    c = coverage_count(uv_to_pixel(uv[fuv].astype(float), 512, 512), 512, 512)
    assert c.max() == 1 and (c > 0).mean() > 0.3
