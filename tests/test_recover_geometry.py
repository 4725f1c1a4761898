"""Geometry from the machine-vision views: MVS, template fit, head pose, geometry maps, CLI,
and the training-set builder from recovered data.

A tiny capture is rendered once per module (real Mitsuba renders, diffcap.testing.mvrender):
the 8 machine-vision cameras of the middle row at 1/16 size (162 x 128), the ICT model with a
sampled identity, frame 0 neutral, frame 1 with an expression and a known head motion (9.3 deg,
7 mm). Stated tolerances (measured here: about 1.6 / 1.8 mm mean, 0.45 deg, 0.8 mm).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from diffcap.core.frames import frame_dir
from diffcap.recover import mapfiles
from diffcap.recover.geometry.run import positions_path
from scipy.spatial.transform import Rotation

from diffcap.core.errors import InputError

MEAN_MM = 2.5       # face-region mean vertex error at 162 x 128, 8 views
P95_MM = 4.5
ROT_DEG = 1.0
TRANS_MM = 2.0
VIEWS = [f"mv{k:02d}" for k in range(8, 16)]


@pytest.fixture(scope="module")
def scene(mi_rgb):
    from diffcap.performer.facemodel import load_face_model
    from diffcap.recover.geometry import pipeline as G
    from diffcap.testing.mvrender import render_views
    from diffcap.testing.scenes import procedural_albedo, two_frame_face
    from diffcap.stage.dome import load_dome

    fm = load_face_model(None)
    ident, weights, poses = two_frame_face(fm)
    dome = load_dome("fastage")
    cams = G.select_cameras(dome.cameras_of("machine_vision"), VIEWS, 1 / 16)
    alb = procedural_albedo(512, 0)
    frames, truth = [], {}
    for f in (0, 1):
        m = fm.mesh(ident, weights[f], poses[f])
        truth[f] = m.positions
        imgs, masks = render_views(m, alb, cams, spp=8, seed=f)
        frames.append((f, imgs, masks))
    cfg = G.GeometryConfig(fit=G.fit_mod.FitConfig(iterations=15), neutral_iterations=20)
    res = G.recover_sequence(frames, cams, fm, cfg)
    return dict(fm=fm, cams=cams, frames=frames, truth=truth, poses=poses, res=res, cfg=cfg, dome=dome,
                ident=ident, weights=weights, albedo=alb)


def test_mvs_points_lie_on_the_surface(scene):
    import trimesh
    from scipy.spatial import cKDTree

    from diffcap.recover.geometry import mvs

    f, imgs, masks = scene["frames"][0]
    cloud = mvs.reconstruct(imgs, masks, scene["cams"])
    m = scene["fm"].mesh(scene["ident"], None)
    tm = trimesh.Trimesh(m.positions, m.faces, process=False)
    samp, fi = trimesh.sample.sample_surface(tm, 200000, seed=0)
    d, j = cKDTree(samp).query(cloud.points)
    assert len(cloud) > 5000
    assert np.median(d) * 1e3 < 1.5          # stereo depth noise at ~2.1 mm/pixel
    assert np.percentile(d, 90) * 1e3 < 4.0
    # normals point outward (agree with the surface normals)
    cos = np.einsum("pi,pi->p", cloud.normals, tm.face_normals[fi[j]])
    assert np.median(cos) > 0.95


def test_fit_keeps_topology_and_is_accurate(scene):
    from diffcap.recover.geometry import pipeline as G

    fm = scene["fm"]
    rows = G.error_table(scene["res"], scene["truth"], fm)
    assert [r["frame"] for r in rows] == [0, 1]
    for r, fg in zip(rows, scene["res"]):
        assert fg.mesh.positions.shape == (fm.n_vertices, 3)
        assert np.array_equal(fg.mesh.faces, fm.neutral_mesh().faces)
        assert r["mean_mm"] < MEAN_MM, r
        assert r["p95_mm"] < P95_MM, r
    # the neutral frame is fitted with zero expression weights; frame 1 finds the jaw
    assert np.all(scene["res"][0].fit.weights == 0)
    assert scene["res"][1].fit.weights[fm.expression_index("jawOpen")] == pytest.approx(0.4, abs=0.15)


def test_head_pose_recovered(scene):
    from diffcap.recover.geometry import pipeline as G

    rows = G.pose_errors(scene["res"], scene["poses"], scene["poses"][0])
    assert rows[1]["rot_true_deg"] == pytest.approx(9.34, abs=0.01)
    assert rows[1]["rot_err_deg"] < ROT_DEG
    assert rows[1]["trans_err_mm"] < TRANS_MM
    # pose-free geometry: the rigid vertices of frame 1 land on the neutral frame's
    from diffcap.recover.geometry.pose import rigid_vertices

    rig = rigid_vertices(scene["fm"])
    d = np.linalg.norm(scene["res"][1].pose_free[rig] - scene["res"][0].pose_free[rig], axis=1)
    assert np.mean(d) * 1e3 < 0.5


def test_kabsch_exact_and_rejects_bad_shapes():
    from diffcap.recover.geometry.pose import kabsch, rotation_angle_deg

    rng = np.random.default_rng(1)
    X = rng.standard_normal((50, 3))
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    t = np.array([0.01, -0.02, 0.03])
    Re, te = kabsch(X, X @ R.T + t)
    assert rotation_angle_deg(R, Re) < 1e-9 and np.abs(Re - R).max() < 1e-12 and np.abs(te - t).max() < 1e-12
    with pytest.raises(InputError):
        kabsch(X[:2], X[:2])


def test_geometry_map_is_the_pose_free_surface(scene):
    from diffcap.performer.geomap import sample_vertices
    from diffcap.recover.geometry.pipeline import uv_box

    fg = scene["res"][1]
    fm = scene["fm"]
    assert fg.geometry.shape == (256, 256, 3) and fg.geometry_mask.dtype == bool
    tmpl = fm.neutral_mesh().with_positions(fg.pose_free)
    back = sample_vertices(fg.geometry, tmpl, ("face",), uv_box(fm, "face"))
    vid = np.unique(tmpl.faces[tmpl.parts["face"]])
    err = np.linalg.norm(back[vid] - fg.pose_free[vid], axis=1)
    assert np.median(err) * 1e3 < 0.5


def test_mvs_bad_input_raises(scene):
    from diffcap.recover.geometry import mvs

    f, imgs, masks = scene["frames"][0]
    with pytest.raises(InputError, match="cameras"):
        mvs.reconstruct(imgs, masks, scene["cams"][:-1])
    bad = imgs.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        mvs.reconstruct(bad, masks, scene["cams"])
    with pytest.raises(InputError, match="no valid disparities"):
        mvs.reconstruct(np.zeros_like(imgs), np.zeros_like(masks), scene["cams"])


# ------------------------------------------------------------------ CLI + training set builder

def _write_capture(root, scene):
    """A capture folder in docs/CAPTURE_LAYOUT.md's layout holding the module's MV renders."""
    from diffcap.capture.dataset import schedule_json
    from diffcap.core import exr
    from diffcap.core.atomic import write_text
    from diffcap.core.config import dump_toml
    from diffcap.stage.cameras import write_calibration

    dome = scene["dome"]
    hs = [c.scaled(1 / 64) for c in dome.cameras_of("high_speed")]
    write_calibration(list(scene["cams"]) + hs, root / "calibration.yml")
    dump_toml(root / "dome.toml", dome.config)
    write_text(root / "schedule.json", json.dumps(schedule_json(dome)))
    write_text(root / "manifest.json", json.dumps({"format": "diffcap.capture/2", "frames": [0, 1], "status": "complete"}))
    for f, imgs, _ in scene["frames"]:
        for cam, img in zip(scene["cams"], imgs):
            exr.write_exr(frame_dir(root, f) / "mv" / f"{cam.name}.exr", {"rgb": img})


@pytest.fixture(scope="module")
def cli_runs(scene, tmp_path_factory):
    from diffcap.cli import main

    root = tmp_path_factory.mktemp("geomcli")
    cap = root / "capture"
    _write_capture(cap, scene)
    rc = main(["recover", "geometry", str(cap), "--out", str(root / "geo"), "--preset", "geometry_tiny"])
    return dict(rc=rc, root=root, cap=cap)


def test_geometry_cli_writes_run_folder(cli_runs, scene):
    from diffcap.core import exr
    from diffcap.recover.geometry import pipeline as G

    assert cli_runs["rc"] == 0
    g = cli_runs["root"] / "geo"
    man = json.loads((g / "manifest.json").read_text())
    assert man["status"] == "complete" and "f0001.npz" in man["outputs"]
    assert (g / "config.toml").is_file() and (g / "previews" / "geometry.png").is_file()
    for f in (0, 1):
        pos = np.load(positions_path(g, f))["positions"]
        # CLI masks come from thresholding the images (no alpha in a capture): same accuracy bound
        e = G.vertex_error(pos, scene["truth"][f], G.face_region(scene["fm"]))
        assert e["mean_mm"] < MEAN_MM, e
        L = exr.read_layers(frame_dir(g, f) / "geometry.exr", {"P": "XYZ", "mask": None})
        assert L["P"].shape == (256, 256, 3)
    fit = json.loads((g / "frames" / "f0001" / "fit.json").read_text())
    assert len(fit["weights"]) == scene["fm"].n_expressions


def test_geometry_cli_bad_capture_is_one_line_error(tmp_path, capsys):
    from diffcap.cli import main

    rc = main(["recover", "geometry", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "capture folder not found" in err[0]


def test_training_set_from_recovered_has_disjoint_split(cli_runs, scene):
    from diffcap.core import exr
    from diffcap.dataset.from_recovered import RecoveredBuildConfig, build_from_recovered
    from diffcap.dataset.layout import TrainingSet

    root = cli_runs["root"]
    stab = root / "stab"
    # stabilized textures: the module's albedo (a stand-in for 'recover stabilize' output)
    a = np.ascontiguousarray(scene["albedo"][::4, ::4])
    n = np.zeros(a.shape, np.float32)
    n[..., 2] = 1
    for f in (0, 1):
        mapfiles.write_maps(stab, f, {"albedo": a, "specular": a[..., 0], "normal_tangent": n})
    cfg = RecoveredBuildConfig(views=["mv10", "mv11", "mv12"], segment_length=1, test_fraction=0.5)
    idx = build_from_recovered(root / "geo", stab, cli_runs["cap"], root / "ts", cfg)
    ts = TrainingSet.open(idx.parent)
    assert ts.source == "recovered" and ts.views == ["v00", "v01", "v02"]
    train, test = set(ts.split_ids("train")), set(ts.split_ids("test"))
    assert train and test and not (train & test) and train | test == {0, 1}
    rgb, mask = ts.crop(1, "v01")
    assert rgb.shape == (256, 256, 3) and mask.shape == (256, 256)
    # the aligned crop is centred on the face: the mask covers the centre, not the corners
    assert mask[118:138, 118:138].mean() > 0.99 and mask[:8, :8].max() == 0
    assert ts.textures(0).shape == (512, 512, 7)
    R, t = ts.pose(1)
    from diffcap.recover.geometry.pose import rotation_angle_deg

    Rt = scene["poses"][1][0]
    assert rotation_angle_deg(R, Rt) < ROT_DEG
    P, m = ts.geometry(1)
    assert P.shape == (256, 256, 3) and 0.25 < m.mean() < 1.0  # face-region coverage (ICT ~0.3+, built-in head 0.298)


def test_nonrigid_refinement_follows_the_cloud():
    """A cloud 1 mm outside the mesh: the refinement moves the fitting vertices out by ~1 mm."""
    import trimesh

    from diffcap.performer.facemodel import load_face_model
    from diffcap.recover.geometry import fit
    from diffcap.recover.geometry.mvs import PointCloud

    fm = load_face_model(None)
    m = fm.neutral_mesh()
    tm = trimesh.Trimesh(m.positions, m.faces, process=False)
    pts, fi = trimesh.sample.sample_surface(tm, 150000, seed=1)
    nrm = tm.face_normals[fi]
    cloud = PointCloud(pts + 0.001 * nrm, nrm, np.ones(len(pts), int))
    S = fit.fitting_vertices(fm)
    out = fit.refine(m.positions, m.faces, S, cloud, fit.FitConfig())
    vn = m.vertex_normals()[S]
    d = np.einsum("pi,pi->p", out[S] - m.positions[S], vn) * 1e3
    assert np.median(d) == pytest.approx(1.0, abs=0.15)
    untouched = np.setdiff1d(np.arange(fm.n_vertices), S)
    assert np.array_equal(out[untouched], m.positions[untouched].astype(np.float64))
