"""``diffcap dataset build`` on a real performer run (performer API, builtin head, tiny size)."""
import json

import numpy as np
import pytest

from diffcap.cli import main


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    perf = tmp_path_factory.mktemp("perf")
    out = tmp_path_factory.mktemp("tset")
    assert main(["synth", "performer", "performer_tiny", "--out", str(perf), "--frames", ":6", "--model", "builtin"]) == 0
    assert main(["dataset", "build", "--performer", str(perf), "--out", str(out), "--spp", "4"]) == 0
    return perf, out


def test_build_matches_performer_truth(built):
    from diffcap.dataset.from_truth import default_landmarks
    from diffcap.dataset.layout import TrainingSet
    from diffcap.performer.run import PerformerRun

    perf, out = built
    run, ts = PerformerRun.open(perf), TrainingSet.open(out)
    assert ts.source == "ground_truth" and len(ts.frames) == run.n_frames
    tr, te = set(ts.split_ids("train")), set(ts.split_ids("test"))
    assert tr and te and not tr & te
    seg_split = {}
    for f in ts.frames:  # the split is by segment
        assert seg_split.setdefault(f.segment, f.split) == f.split
    for f in ts.frames:
        G, m = ts.geometry(f.id)
        Gp, mp = run.geometry_map(f.id, with_mask=True)
        assert np.array_equal(m > 0.5, mp)
        np.testing.assert_array_equal(G[mp], Gp[mp])
        R, t = ts.pose(f.id)
        Rp, tp = run.pose(f.id)
        np.testing.assert_allclose(R, Rp, atol=1e-7)
        np.testing.assert_allclose(t, tp, atol=1e-7)
        assert ts.textures(f.id).shape == (512, 512, 7)
    # crops are aligned: the fixed landmarks' centroid projects to the crop centre and lies on the face
    lm = default_landmarks(run.neutral_mesh())
    for f in (ts.frames[0].id, ts.frames[-1].id):
        P = run.mesh(f).positions[lm]
        for v, cam in ts.cameras(f).items():
            c = cam.project(P.mean(0, keepdims=True))[0]
            assert np.abs(c - (cam.width - 1) / 2).max() < 1e-6
            rgb, mask = ts.crop(f, v)
            assert mask[int(round(c[1])), int(round(c[0]))] == 1.0
            assert 0.2 < mask.mean() < 0.9 and rgb[mask > 0.99].mean() > 0.01
    # the crops' lights are stored in the renderer's format (the crop renderer's point lights)
    from diffcap.dataset.crops import DEFAULT_LIGHTS

    assert [(L.kind, L.position, L.intensity) for L in ts.lights()] == [("point", L.position, L.intensity)
                                                                        for L in DEFAULT_LIGHTS]
    assert ts.dome() is None
    assert (out / "previews" / "crops.png").is_file()
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete"


def test_build_errors_are_one_line(tmp_path, capsys):
    assert main(["dataset", "build", "--performer", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "performer.json" in capsys.readouterr().err
    assert main(["dataset", "build", "--performer", "toy", "--out", str(tmp_path / "o"), "--capture", "x"]) == 2
    assert not (tmp_path / "o" / "index.json").exists()


def test_build_cli_rejects_incomplete_arguments(tmp_path, capsys):
    from diffcap.cli import main

    assert main(["dataset", "build", "--out", str(tmp_path / "a")]) == 2
    assert main(["dataset", "build", "--recovered", "g", "s", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["diffcap: error: dataset build: give --performer RUN (ground truth) or --recovered GEOMETRY "
                   "STABILIZED --capture CAPTURE",
                   "diffcap: error: --recovered needs --capture CAPTURE (the machine-vision images for the crops)"]
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_crop_renders_are_the_same_bytes_every_run(mi_rgb):
    """With the mesh's own normals the crops do not depend on thread timing (Mitsuba's
    recompute_vertex_normals sums with atomics, so its last bits vary on more than one thread)."""
    import hashlib

    from diffcap.dataset import crops
    from diffcap.testing.scenes import uv_sphere

    P, F, UV, N, _ = uv_sphere(0.1, 96, 192).render_arrays()
    albedo = np.random.default_rng(0).random((32, 32, 3)).astype(np.float32)
    cams = {f"v{i}": crops.look_at_camera(np.array([0.3 * np.sin(i), 0.05 * i, 0.5]), np.zeros(3), 30.0, 64)
            for i in range(2)}
    digests = set()
    for _ in range(6):
        imgs, masks = crops.render_crops(P, F, UV, albedo, cams, spp=4, seed=3, normals=N)
        digests.add(hashlib.sha256(b"".join(imgs[k].tobytes() + masks[k].tobytes() for k in sorted(imgs))).hexdigest())
        assert all(float(masks[k].max()) == 1.0 and float(imgs[k].max()) > 0 for k in imgs)
    assert len(digests) == 1


_RENDER_DIGEST = """
import hashlib, sys
import numpy as np
from diffcap.core import mitsuba_env
mitsuba_env.init("rgb", threads=int(sys.argv[1]) or None)
from diffcap.dataset import crops
from diffcap.testing.scenes import uv_sphere
P, F, UV, N, _ = uv_sphere(0.1, 96, 192).render_arrays()
albedo = np.random.default_rng(0).random((32, 32, 3)).astype(np.float32)
cams = {f"v{i}": crops.look_at_camera(np.array([0.3 * np.sin(i), 0.05 * i, 0.5]), np.zeros(3), 30.0, 64) for i in range(2)}
imgs, masks = crops.render_crops(P, F, UV, albedo, cams, spp=4, seed=3, normals=N)
print(hashlib.sha256(b"".join(imgs[k].tobytes() + masks[k].tobytes() for k in sorted(imgs))).hexdigest())
"""


def test_crop_renders_are_the_same_bytes_across_processes_threads_and_load(tmp_path):
    """Fresh processes with 1, 2 and 8 Dr.Jit threads, the last while two other processes spin
    on the CPU: the crops are the same bytes (what run-to-run comparisons of trained assets need)."""
    import os
    import subprocess
    import sys

    script = tmp_path / "digest.py"
    script.write_text(_RENDER_DIGEST)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    run = lambda th: subprocess.run([sys.executable, str(script), str(th)], env=env, check=True,  # noqa: E731
                                    capture_output=True, text=True).stdout.split()[-1]
    digests = {run(1), run(2)}
    burners = [subprocess.Popen([sys.executable, "-c", "import time\nt=time.time()\nwhile time.time()-t<120: pass"])
               for _ in range(2)]
    try:
        digests.add(run(8))
    finally:
        for b in burners:
            b.kill()
            b.wait()
    assert len(digests) == 1, digests


def test_crops_follow_lamberts_law_without_light_selection_noise(mi_rgb):
    """A grey diffuse sphere under two point lights at 4 spp: every fully covered pixel away from the
    terminators holds Lambert's law for the lights that reach it, those lit by one light included
    (a render of both lights at once, where Mitsuba's ``direct`` picks one light per sample, left
    black the pixels whose 4 samples all drew the hidden light)."""
    from diffcap.dataset import crops
    from diffcap.dataset.layout import PointLight
    from diffcap.testing.scenes import uv_sphere

    r, albedo = 0.1, 0.5
    P, F, UV, N, _ = uv_sphere(r, 96, 192).render_arrays()
    cam = crops.look_at_camera(np.array([0.0, 0.0, 0.5]), np.zeros(3), 30.0, 64)
    lights = (PointLight((0.6, 0.0, 0.2), (0.5, 0.5, 0.5)), PointLight((-0.6, 0.1, 0.2), (0.3, 0.3, 0.3)))
    imgs, masks = crops.render_crops(P, F, UV, np.full((8, 8, 3), albedo, np.float32), {"v": cam}, lights,
                                     spp=4, seed=1, normals=N)
    # the sphere at every pixel centre: first hit X, normal n, and Lambert's radiance albedo/pi I cos / d^2
    d, o = cam.pixel_rays(), cam.center
    b = d @ o
    disc = b ** 2 - (o @ o - r * r)
    X = o + (-b - np.sqrt(np.maximum(disc, 0)))[..., None] * d
    n = X / r
    expect, cos = np.zeros(d.shape[:2]), []
    for L in lights:
        w = np.asarray(L.position) - X
        dist = np.linalg.norm(w, axis=-1)
        cos.append(np.einsum("hwc,hwc->hw", n, w) / dist)
        expect += albedo / np.pi * L.intensity[0] * np.maximum(cos[-1], 0) / dist ** 2
    cos = np.stack(cos)
    sel = (masks["v"] == 1) & (disc > 0) & (-np.einsum("hwc,hwc->hw", n, d) > 0.3) & (np.abs(cos).min(0) > 0.15)
    one_light = sel & ((cos > 0).sum(0) == 1)
    assert sel.sum() > 800 and one_light.sum() > 300, (sel.sum(), one_light.sum())
    img = imgs["v"]
    np.testing.assert_array_equal(img[..., 0], img[..., 1])
    rel = np.abs(img[..., 0][sel] / expect[sel] - 1)
    # what is left is the pixel footprint's noise (4 samples over a shading gradient): measured median 0.7 %,
    # max 6.9 % on these pixels; picking one light per sample makes a one-light pixel 0, 0.5, 1, 1.5 or 2 x its value
    assert not np.any(img[..., 0][one_light] == 0)
    assert np.median(rel) < 0.02 and rel.max() < 0.15, (np.median(rel), rel.max())
