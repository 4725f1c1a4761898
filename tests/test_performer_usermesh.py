"""Your own head (``synth performer --model FILE``): OBJ without UVs in centimetres with blendshape
OBJs, PLY with UVs split at seams, GLB with ARKit-named morph targets (all built here by
diffcap.testing.heads), a tiny capture of one, and bad input as one-line errors; plus the built-in
head's arrays, which must not change when its builder is refactored."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from diffcap import cli
from diffcap.core.errors import InputError
from diffcap.performer import usermesh
from diffcap.performer.facemodel import load_face_model
from diffcap.testing import heads

#: SHA-256 over the built-in head's arrays (sorted keys; name, dtype, shape, bytes), recorded
#: from build_fallback_arrays before it was split into named steps.
FALLBACK_DIGEST = "51a3797c13d2110756e6d6150190c5addc9d46966e966bcc06ba51b34f7a0b2c"


def _digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        v = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(v.dtype).encode())
        h.update(str(v.shape).encode())
        h.update(v.tobytes())
    return h.hexdigest()


def test_fallback_arrays_unchanged(tmp_path, monkeypatch):
    from diffcap.performer.fallback import build_fallback_arrays

    monkeypatch.setenv("DIFFCAP_CACHE", str(tmp_path))   # build, not read a cache
    assert _digest(build_fallback_arrays()) == FALLBACK_DIGEST
    assert _digest(build_fallback_arrays()) == FALLBACK_DIGEST  # and the cached copy reads back the same


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("heads")
    return {"obj": heads.write_obj_head(root / "obj"), "ply": heads.write_ply_head(root / "ply" / "head.ply"),
            "glb": heads.write_glb_head(root / "glb" / "head.glb"),
            "gltf": heads.write_gltf_head(root / "gltf" / "head.gltf"), **heads.write_junk(root / "junk")}


@pytest.fixture(scope="module", autouse=True)
def _own_cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("DIFFCAP_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


def test_obj_head_in_centimetres_with_blendshape_objs(files):
    m = load_face_model(files["obj"])
    P, F = heads.ellipsoid_head()
    assert m.name == "user" and m.n_identity == 0 and m.n_vertices == len(P) and len(m.faces) == len(F)
    assert m.notes[0].startswith("units: centimetres")
    # cm -> m, bounding-box centre at the origin
    centre = 0.5 * (P.min(0) + P.max(0))
    np.testing.assert_allclose(m.neutral, P - centre, atol=1e-6)
    # no UVs in the file: an xatlas atlas inside [0, 1], one UV per face corner
    assert "xatlas" in m.notes[1] and m.face_uv.shape == m.faces.shape
    assert m.uv.min() >= 0 and m.uv.max() <= 1
    # jawOpen.obj (ICT name) and eyeBlinkLeft.obj (ARKit name: the face's own left, +x) -> _L
    shapes = heads.head_shapes(P)
    np.testing.assert_allclose(m.expression_basis[m.expression_index("jawOpen")], shapes["jawOpen"], atol=2e-6)
    np.testing.assert_allclose(m.expression_basis[m.expression_index("eyeBlink_L")], shapes["eyeBlinkLeft"], atol=2e-6)
    assert not m.expression_basis[m.expression_index("eyeBlink_R")].any()
    assert m.left_suffix == "_L"
    # the head is all skin; its front half is the face
    assert set(m.parts["face"]) | set(m.parts["head_neck"]) == set(range(len(F)))
    assert (m.neutral[m.faces[m.parts["face"]]].mean(1)[:, 2] > 0).all()
    assert m.mesh().parts["eyes"].size == 0 and m.landmarks.shape == (68,)


def test_ply_head_keeps_its_uvs_and_welds_seams(files):
    m = load_face_model(files["ply"])
    P, F = heads.ellipsoid_head()
    assert m.n_vertices == len(P) and len(m.faces) == len(F)       # seam copies welded back
    assert m.notes[0].startswith("units: metres") and m.notes[1] == "UVs: from the file"
    _, Fs, uv, vmap = heads._split_at_seams(P, F)
    # every triangle keeps its corners' UVs from the file
    np.testing.assert_allclose(m.uv[m.face_uv], uv[Fs], atol=1e-6)
    np.testing.assert_allclose(m.neutral[m.faces], (P - 0.5 * (P.min(0) + P.max(0)))[vmap[Fs]], atol=1e-6)


def test_glb_morph_targets_drive_arkit_expressions(files):
    from scipy.spatial import cKDTree

    m = load_face_model(files["glb"])
    P, _ = heads.ellipsoid_head()
    assert m.n_vertices == len(P) and "expressions: eyeBlink_L, jawOpen" in m.notes
    # welding keeps the file's (seam-split) order: match model vertices to the ellipsoid's
    dist, orig = cKDTree(P - 0.5 * (P.min(0) + P.max(0))).query(m.neutral)
    assert dist.max() < 1e-6 and len(set(orig)) == len(P)
    shapes = {k: v[orig] for k, v in heads.head_shapes(P).items()}
    np.testing.assert_allclose(m.expression_basis[m.expression_index("jawOpen")], shapes["jawOpen"], atol=1e-7)
    np.testing.assert_allclose(m.expression_basis[m.expression_index("eyeBlink_L")], shapes["eyeBlinkLeft"], atol=1e-7)
    # a Live Link CSV's EyeBlinkLeft drives the shape that moves the face's left (+x)
    from diffcap.performer.arkit_csv import model_sides

    assert model_sides(m) == ("_L", False)
    w = np.zeros(m.n_expressions, np.float32)
    w[m.expression_index("jawOpen")] = 0.5
    np.testing.assert_allclose(m.positions(None, w) - m.neutral, 0.5 * shapes["jawOpen"], atol=1e-7)


def test_gltf_with_an_external_buffer_reads_as_the_glb(files):
    a, b = load_face_model(files["glb"]), load_face_model(files["gltf"])
    assert np.array_equal(a.neutral, b.neutral) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.expression_basis, b.expression_basis) and np.array_equal(a.uv, b.uv)


def test_arkit_names_and_the_one_sided_split():
    assert usermesh.shape_targets("eyeBlinkLeft") == [("eyeBlink_L", 0)]
    assert usermesh.shape_targets("EyeBlinkRight") == [("eyeBlink_R", 0)]
    assert usermesh.shape_targets("blendShape1.jawOpen") == [("jawOpen", 0)]
    assert usermesh.shape_targets("mouthSmile_R") == [("mouthSmile_R", 0)]
    assert usermesh.shape_targets("browInnerUp") == [("browInnerUp_L", 1), ("browInnerUp_R", -1)]
    assert usermesh.shape_targets("tongueOut") == [] and usermesh.shape_targets("smirk") == []
    x = np.linspace(-0.05, 0.05, 11)
    neutral = np.stack([x, 0 * x, 0 * x], 1)
    d = np.tile([0.0, 0.004, 0.0], (11, 1))
    basis, ignored = usermesh._expression_basis(neutral, {"browInnerUp": d, "smirk": d}, "t")
    L, R = basis[usermesh.ICT_EXPRESSIONS.index("browInnerUp_L")], basis[usermesh.ICT_EXPRESSIONS.index("browInnerUp_R")]
    np.testing.assert_allclose(L + R, d, atol=1e-9)                 # the halves sum to the shape
    np.testing.assert_allclose(L[:, 1], 0.004 * np.clip(0.5 + x / 0.02, 0, 1), atol=1e-9)
    assert ignored == ["smirk"]
    with pytest.raises(InputError, match="both drive eyeBlink_L"):
        usermesh._expression_basis(neutral, {"eyeBlinkLeft": d, "eyeBlink_L": d}, "t")


def test_units_are_detected_or_refused(tmp_path):
    assert usermesh.unit_scale(np.array([[0, 0, 0], [0.16, 0.22, 0.19]]), tmp_path) == (1.0, "metres")
    assert usermesh.unit_scale(np.array([[0, 0, 0], [16, 22, 19]]), tmp_path) == (0.01, "centimetres")
    assert usermesh.unit_scale(np.array([[0, 0, 0], [160, 220, 190]]), tmp_path) == (0.001, "millimetres")
    with pytest.raises(InputError, match="fits no head size"):
        usermesh.unit_scale(np.array([[0, 0, 0], [2.0, 3.0, 2.0]]), tmp_path)


@pytest.mark.parametrize("kind", ["obj", "ply", "glb"])
def test_synth_performer_with_a_head_file(files, tmp_path, kind):
    out = tmp_path / f"perf_{kind}"
    rc = cli.main(["synth", "performer", "performer_tiny", "--out", str(out), "--frames", ":3", "--model",
                   str(files[kind]), "--set", "textures.size=64", "--set", "geomap_size=32"])
    assert rc == 0
    info = json.loads((out / "performer.json").read_text())
    assert info["model"]["kind"] == "user" and info["model"]["notes"][0].startswith("units:")
    assert info["identity"] == [] and info["geomap_uv_box"] == [0.0, 0.0, 1.0, 1.0]
    from diffcap.performer.run import PerformerRun

    run = PerformerRun.open(out)
    assert run.neutral_maps().albedo.shape == (64, 64, 3)
    # rigid head motion: frame 2's posed mesh is R @ (un-posed) + t with a real rotation
    R, t = run.pose(2)
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) > 0.1
    local, posed = run.mesh(2, posed=False), run.mesh(2)
    np.testing.assert_allclose(posed.positions, local.positions @ R.T + t, atol=1e-6)


def test_tiny_capture_of_a_glb_head(files, tmp_path):
    perf, cap = tmp_path / "perf", tmp_path / "cap"
    assert cli.main(["synth", "performer", "performer_tiny", "--out", str(perf), "--frames", ":2", "--model",
                     str(files["glb"]), "--set", "textures.size=64"]) == 0
    assert cli.main(["synth", "capture", "capture_tiny", "--performer", str(perf), "--out", str(cap),
                     "--frames", "0:1"]) == 0
    from diffcap.core import exr

    rgb = exr.read_layers(cap / "frames" / "f0000" / "mv" / "mv11.exr", {"rgb": "RGB"})["rgb"]
    alpha = exr.read_layers(cap / "frames" / "f0000" / "gt" / "mv11.exr", {"alpha": None})["alpha"][..., 0]
    # the head fills the middle of the view and is lit; the background is dark
    assert 0.15 < (alpha > 0.5).mean() < 0.9
    assert rgb[alpha > 0.5].mean() > 5 * max(rgb[alpha < 0.01].mean(), 1e-4)


@pytest.mark.parametrize("key, message", [
    ("missing", "no such mesh file"), ("empty", "no faces"), ("soup", "not a head surface"),
    ("fan", "not a head surface"), ("broken_glb", "unreadable glTF"), ("broken_gltf", "unreadable glTF"),
])
def test_bad_head_files_are_one_line_errors(files, tmp_path, capsys, key, message):
    path = files[key] if key in files else tmp_path / "nothere.obj"
    rc = cli.main(["synth", "performer", "performer_tiny", "--out", str(tmp_path / "o"), "--frames", ":2",
                   "--model", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_a_glb_head_through_the_honest_chain(files, tmp_path):
    """Every later stage on a user's head: capture -> recover geometry (the head file as the
    template) -> recover photometric on that geometry -> stabilize -> dataset build --recovered ->
    train -> infer; then validate the geometry against the truth."""
    o = {k: tmp_path / k for k in ("perf", "cap", "geo", "pho", "stab", "ds", "train", "inf", "val")}
    mv = '["mv08","mv09","mv10","mv11","mv12","mv13","mv14","mv15"]'
    steps = [
        ["synth", "performer", "performer_tiny", "--out", o["perf"], "--frames", ":5", "--model", files["glb"],
         "--set", "textures.size=128"],
        ["synth", "capture", "capture_tiny", "--performer", o["perf"], "--out", o["cap"], "--frames", "0:4",
         "--set", f"views.machine_vision={mv}", "--set", "views.machine_vision_scale=0.0625"],
        ["recover", "geometry", o["cap"], "--out", o["geo"], "--preset", "geometry_tiny", "--template", files["glb"]],
        ["recover", "photometric", o["cap"], "--out", o["pho"], "--preset", "photometric_head", "--geometry", o["geo"],
         "--set", "merge.size=128"],
        ["recover", "stabilize", o["pho"], "--out", o["stab"], "--preset", "stabilize_tiny"],
        ["dataset", "build", "--recovered", o["geo"], o["stab"], "--capture", o["cap"], "--out", o["ds"],
         "--set", "segment_length=2"],
        ["train", "tiny", "--data", o["ds"], "--out", o["train"], "--set", "schedule.stage1_steps=20",
         "--set", "schedule.stage2_steps=20", "--set", "schedule.stage3_steps=20", "--set", "schedule.eval_interval=20"],
        ["infer", o["train"] / "best.pt", o["ds"], "--out", o["inf"]],
        ["validate", o["cap"], "--geometry-run", o["geo"], "--out", o["val"]],   # the truth enters here only
    ]
    for argv in steps:
        assert cli.main([str(a) for a in argv]) == 0, argv[:2]
    from diffcap.core import exr

    # the template is the head itself (identity-only): the error is the MVS cloud's at 162 x 128
    # pixels; measured 2.0 mm mean and at most 1.6 degrees of pose error over the 4 frames
    geo = json.loads((o["val"] / "geometry" / "geometry_metrics.json").read_text())
    assert geo["summary"]["mean_mm"] < 4.0
    assert max(p["rot_err_deg"] for p in geo["pose_error"]) < 3.0
    # one high-speed view covers part of the atlas (measured 13 % of the 128^2 texels)
    w = exr.read_exr(o["pho"] / "frames" / "f0000" / "maps.exr")["weight"] > 0
    assert 0.05 < w.mean() < 0.5
    assert len(json.loads((o["ds"] / "index.json").read_text())["frames"]) == 4
    assert len([p for p in o["inf"].iterdir() if p.is_dir()]) == 16      # 4 frames x 4 crop views
