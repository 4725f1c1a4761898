"""The run folder end to end: `diffcap synth performer` (CLI), determinism, PerformerRun
reading (mesh at any time, maps, wrinkle maps, geometry maps), and bad input."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from diffcap import cli
from diffcap.core.errors import InputError
from diffcap.performer.run import PerformerRun, frame_dir


def _digest(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "manifest.json"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("perf") / "run"
    rc = cli.main(["synth", "performer", "performer_tiny", "--out", str(out), "--seed", "11", "--frames", ":4",
                   "--set", "textures.size=128"])
    assert rc == 0
    return out


def test_layout_and_determinism(run_dir, tmp_path):
    for rel in ("config.toml", "manifest.json", "performer.json", "performance.json", "neutral/mesh.ply",
                "neutral/maps.exr", "neutral/geometry.exr", "previews/frames.png", "previews/textures.png",
                "previews/wrinkles.png"):
        assert (run_dir / rel).is_file(), rel
    for f in range(4):
        for rel in ("mesh.ply", "geometry.exr", "maps.exr", "wrinkles.exr", "frame.json"):
            assert (frame_dir(run_dir, f) / rel).is_file()
    man = json.loads((run_dir / "manifest.json").read_text())
    assert man["status"] == "complete" and man["seed"] == 11 and "frames/f0003/maps.exr" in man["outputs"]
    again = tmp_path / "again"
    assert cli.main(["synth", "performer", "performer_tiny", "--out", str(again), "--seed", "11", "--frames", ":4",
                     "--set", "textures.size=128"]) == 0
    assert _digest(run_dir) == _digest(again)        # same seed, same bytes


def test_reader(run_dir):
    import trimesh

    run = PerformerRun.open(run_dir)
    assert run.n_frames == 4 and run.fps == 24 and run.neutral_frame == 0
    assert run.frame_time(3) == pytest.approx(3 / 24)
    # mesh_at(frame time) is the stored PLY (vertices split at seams carry the model id "vid")
    ply = trimesh.load(frame_dir(run_dir, 2) / "mesh.ply", process=False)
    vid = np.asarray(ply.metadata["_ply_raw"]["vertex"]["data"]["vid"])
    m2 = run.mesh_at(run.frame_time(2))
    np.testing.assert_allclose(np.asarray(ply.vertices), m2.positions[vid], atol=1e-7)
    # ... and it moves between frames (subframes at 912 Hz see different geometry), continuously
    d = [np.abs(run.mesh_at(run.frame_time(2) + k / 912).positions - m2.positions).max() for k in (1, 2, 5)]
    assert 1e-6 < d[0] < d[2] < 0.05 and d[1] < 2.5 * d[0] + 1e-6
    # pose and weights agree with frame.json
    info = run.frame_info(2)
    R, t = run.pose(2)
    np.testing.assert_allclose(R, info["pose"]["R"], atol=1e-12)
    w = run.weights(2)
    assert w[run.model.expression_index("jawOpen")] == pytest.approx(info["weights"]["jawOpen"])
    # un-posed geometry map of the frame samples back onto the un-posed mesh
    g, mask = run.geometry_map(2, with_mask=True)
    assert g.shape == (256, 256, 3) and mask.mean() > 0.5
    # maps: neutral frame equals the neutral maps; wrinkle maps vanish there
    n = run.neutral_maps()
    assert n.resolution == (128, 128)
    np.testing.assert_array_equal(run.maps(0).albedo, n.albedo)
    wm = run.wrinkle_maps(0)
    assert all(not np.any(v) for v in wm.values())
    assert any(np.any(v) for v in run.wrinkle_maps(3).values())
    with pytest.raises(InputError, match="frame 9"):
        run.maps(9)


def test_builtin_model_run(tmp_path):
    out = tmp_path / "b"
    assert cli.main(["synth", "performer", "performer_tiny", "--out", str(out), "--frames", ":2", "--model", "builtin",
                     "--set", "textures.size=64"]) == 0
    run = PerformerRun.open(out)
    assert run.model_path == "builtin" and run.mesh_at(0.01).n_vertices == run.model.n_vertices


def test_bad_input(run_dir, tmp_path, capsys):
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("Timecode,BlendShapeCount\n00:00:00:00.000,61\n00:00:00:01.000,61\n")
    out = tmp_path / "never"
    rc = cli.main(["synth", "performer", "performer_tiny", "--out", str(out), "--csv", str(bad_csv)])
    assert rc == 2 and "missing column" in capsys.readouterr().err
    assert not out.exists()                               # nothing half-written
    assert cli.main(["synth", "performer", "no_such_preset", "--out", str(out)]) == 2
    with pytest.raises(InputError, match="performer.json"):
        PerformerRun.open(tmp_path)
    # a corrupt frame texture is named
    import shutil
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    p = frame_dir(copy, 1) / "maps.exr"
    p.write_bytes(p.read_bytes()[:200])
    with pytest.raises(InputError, match="maps.exr"):
        PerformerRun.open(copy).maps(1)


def test_a_run_opens_its_model_by_key(run_dir, tmp_path):
    """A run opens the model whose files hash to its key: the content key it is written with, or
    the legacy key of runs written before (file times in it); any other key is refused in one line."""
    import shutil

    from diffcap.performer.facemodel import model_key

    run = PerformerRun.open(run_dir)
    path = run.model_path
    if path == "builtin":
        pytest.skip("needs the ICT model (the built-in head's key has no legacy form)")
    assert run.info["model"]["key"] == model_key(path)
    for key, ok in ((model_key(path, legacy=True), True), ("0" * 24, False)):
        copy = tmp_path / key
        shutil.copytree(run_dir, copy)
        info = json.loads((copy / "performer.json").read_text())
        info["model"]["key"] = key
        (copy / "performer.json").write_text(json.dumps(info))
        if ok:
            assert PerformerRun.open(copy).model.n_vertices > 0
        else:
            with pytest.raises(InputError, match="changed since the run was written"):
                PerformerRun.open(copy).model
