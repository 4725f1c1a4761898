"""End to end on the real chain: ``synth performer`` -> ``synth capture`` -> ``recover photometric
--geometry truth`` -> ``validate``; truth layers refused by ``recover``; and bad inputs (missing
subframe, mismatched resolution, NaN) -> one clear error."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from diffcap.cli import main
from diffcap.core import exr
from diffcap.core.errors import InputError


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory, mi_rgb):
    root = tmp_path_factory.mktemp("chain")
    assert main(["synth", "performer", "performer_tiny", "--out", str(root / "perf"), "--seed", "0", "--set", "frames=2"]) == 0
    assert main(["synth", "capture", "capture_tiny", "--performer", str(root / "perf"), "--out", str(root / "cap"),
                 "--frames", "0:1", "--set", "static=true"]) == 0
    return root / "cap"


def test_recover_and_validate(capture_dir, tmp_path, capsys):
    from diffcap.capture.truth import TRUTH_GEOMETRY_NOTE

    out = tmp_path / "rec"
    assert main(["recover", "photometric", str(capture_dir), "--out", str(out), "--preset", "photometric_sphere",
                 "--set", "merge.size=128", "--set", "layer='rgb'", "--geometry", "truth"]) == 0
    maps = exr.read_exr(out / "frames" / "f0000" / "maps.exr")
    for ch in ("albedo.R", "specular", "normal.X", "normal_tangent.Z", "weight"):
        assert ch in maps
    w = maps["weight"] > 0
    assert w.mean() > 0.05
    # tangent normals are unit and point out of the surface
    nt = np.stack([maps[f"normal_tangent.{c}"] for c in "XYZ"], -1)[w]
    assert np.allclose(np.linalg.norm(nt, axis=-1), 1.0, atol=1e-3) and (nt[:, 2] > 0).all()
    assert (out / "previews" / "f0000.png").is_file()
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete" and "frames/f0000/maps.exr" in man["outputs"]
    # made with ground-truth geometry: the manifest says so on its first key line
    assert (out / "manifest.json").read_text().splitlines()[1].strip().startswith(f'"GROUND_TRUTH_USED": "{TRUTH_GEOMETRY_NOTE}')

    # validation may read the noise-free radiance layer (recovery may not: test_recover_refuses_truth_layers)
    val = tmp_path / "val"
    assert main(["validate", str(capture_dir), "--geometry", "truth", "--out", str(val), "--preset",
                 "photometric_sphere", "--no-sweeps"]) == 0
    m = json.loads((val / "metrics.json").read_text())
    cam = m["frames"]["0"]["cameras"]["hs00"]
    # a 64 x 36 pixel head, static, noise-free: measured ~4 deg / ~3 %; the bounds leave room for
    # self-shadowing and pixel mixing at this size but catch a broken pipeline (tens of degrees)
    assert cam["skin_pixels"] > 300
    assert cam["diffuse_normal_g_deg"]["mean"] < 8.0
    assert cam["albedo_rel"]["G"]["median"] < 0.06
    sep = cam["separation"]
    assert sep["specular_leakage_cross"] < 0.05
    assert m["frames"]["0"]["merged"]["normal_tangent_deg"]["mean"] < 8.0
    report = (val / "report.md").read_text()
    assert "What causes the residuals" in report and "hs00" in report
    assert report.splitlines()[0] == f"**{TRUTH_GEOMETRY_NOTE}**"
    assert (val / "figures" / "hist_normals.png").is_file()


def test_recover_refuses_truth_layers_and_needs_geometry(capture_dir, tmp_path, capsys):
    """``recover photometric`` reads the recorded layer only, and never falls back to truth geometry."""
    args = ["recover", "photometric", str(capture_dir), "--out", str(tmp_path / "r"), "--set", "merge.size=32"]
    assert main(args + ["--preset", "photometric_sphere", "--geometry", "truth"]) == 2  # layer = "radiance"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "layer = 'radiance'" in err[0] and "validate" in err[0]
    assert main(args) == 2  # --geometry is required (argparse: usage + exit code 2, returned by main)
    assert "the following arguments are required: --geometry" in capsys.readouterr().err


def _copy(capture_dir, tmp_path):
    dst = tmp_path / "bad"
    shutil.copytree(capture_dir, dst)
    return dst


def _recover(cap, tmp_path):
    from diffcap.capture.truth import TruthGeometry
    from diffcap.recover.cli import load_eval_preset
    from diffcap.recover.photometric.pipeline import run_photometric

    cfg, _ = load_eval_preset("photometric_sphere", ["merge.size=64", "layer='rgb'"])
    return run_photometric(cap, tmp_path / "out", cfg, geometry=TruthGeometry(cap))


def test_missing_subframe(capture_dir, tmp_path):
    cap = _copy(capture_dir, tmp_path)
    f = cap / "frames" / "f0000" / "hs" / "hs00" / "k03_gx_lat.exr"
    f.unlink()
    with pytest.raises(InputError, match="k03_gx_lat.exr: missing subframe 3"):
        _recover(cap, tmp_path)
    assert not (tmp_path / "out" / "frames" / "f0000" / "maps.exr").exists()


def test_mismatched_resolution(capture_dir, tmp_path):
    cap = _copy(capture_dir, tmp_path)
    f = cap / "frames" / "f0000" / "hs" / "hs00" / "k05_gx_lon.exr"
    exr.write_exr(f, {"rgb": np.zeros((10, 12, 3), np.float32)})
    with pytest.raises(InputError, match=r"k05_gx_lon.exr: layer rgb is 12x10, expected 64x36"):
        _recover(cap, tmp_path)


def test_nan_subframe(capture_dir, tmp_path):
    cap = _copy(capture_dir, tmp_path)
    f = cap / "frames" / "f0000" / "hs" / "hs00" / "k09_gz_lat.exr"
    ch = exr.read_exr(f)
    img = exr.layer(ch, "rgb", "RGB")
    img[3, 4, 1] = np.nan
    exr.write_exr(f, {"rgb": img})
    with pytest.raises(InputError, match=r"k09_gz_lat.exr: channel rgb.G holds 1 NaN/Inf"):
        _recover(cap, tmp_path)


def test_cli_error_is_one_line(capture_dir, tmp_path, capsys):
    rc = main(["recover", "photometric", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--geometry", "g"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "capture folder not found" in err[0]


def test_recover_resumes_and_refuses_another_config(capture_dir, tmp_path, capsys):
    """A rerun skips finished frames (files untouched), redoes an unfinished one, refuses a different config."""
    out = tmp_path / "rec"
    args = ["recover", "photometric", str(capture_dir), "--out", str(out), "--preset", "photometric_sphere",
            "--geometry", "truth", "--set", "layer='rgb'", "--set", "merge.size=64"]
    assert main(args) == 0
    d = out / "frames" / "f0000"
    view = next((d / "views").glob("*.exr"))
    stamp = (d / "maps.exr").stat().st_mtime_ns, view.stat().st_mtime_ns
    assert main(args) == 0
    assert ((d / "maps.exr").stat().st_mtime_ns, view.stat().st_mtime_ns) == stamp  # skipped
    (d / "maps.exr").unlink()  # as if killed before the frame's last file
    assert main(args) == 0
    assert (d / "maps.exr").is_file() and view.stat().st_mtime_ns != stamp[1]
    capsys.readouterr()
    assert main(args[:-1] + ["merge.size=32"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a recovery with another config (merge.size: 64 -> 32); use a new --out" in err[0], err


@pytest.fixture(scope="module")
def wide_capture(capture_dir, mi_rgb):
    """The chain's performer at twice the high-speed size (128 x 72): there the face window is smaller
    than the image (at 64 x 36 the head and its ring fill the frame)."""
    root = capture_dir.parent
    assert main(["synth", "capture", "capture_tiny", "--performer", str(root / "perf"), "--out", str(root / "wide"),
                 "--frames", "0:1", "--set", "static=true", "--set", "views.machine_vision=[]",
                 "--set", "views.high_speed_scale=0.03125"]) == 0
    return root / "wide"


@pytest.mark.parametrize("preset", ["photometric_sphere", "photometric_paper"])
def test_face_window_gives_the_whole_image_values(wide_capture, tmp_path, preset):
    """Each camera cropped to its face window (the default) writes the whole-image run's image maps
    bit for bit, in a file whose data window is that window, and the whole-image run's UV maps bit
    for bit: the texels' pixel positions are rounded in whole-image coordinates and then shifted by
    the window's corner (``Camera.origin``, exact), so the bilinear samples, which take the position
    at full float precision (OpenCV 5.1's remap, the Dr.Jit taps), are the same. photometric_sphere
    runs the numpy recovery (the dome specular model, shadowing), photometric_paper the Dr.Jit
    kernels where they run."""
    import OpenEXR

    from diffcap.capture.layout import CaptureFolder
    from diffcap.capture.truth import TruthGeometry
    from diffcap.recover.mapfiles import maps_path, view_path
    from diffcap.recover.photometric.pipeline import face_window

    from diffcap.recover.cli import load_eval_preset

    cap = CaptureFolder(wide_capture)
    zscale = load_eval_preset(preset, [])[0].merge.zbuffer_scale  # the window's ring is in z-buffer pixels
    wins = [face_window(c, TruthGeometry(wide_capture)(0), zscale) for c in cap.hs]
    assert all(w * h < c.width * c.height for (_, _, w, h), c in zip(wins, cap.hs)), wins  # it does crop
    out = {}
    for crop in ("true", "false"):
        out[crop] = tmp_path / crop
        assert main(["recover", "photometric", str(wide_capture), "--out", str(out[crop]), "--preset",
                     preset, "--geometry", "truth", "--set", "layer='rgb'", "--set", "merge.size=64",
                     "--set", "flow.method='dis'", "--set", f"crop={crop}"]) == 0
    for c, (x0, y0, w, h) in zip(cap.hs, wins):
        a, b = exr.read_exr(view_path(out["false"], 0, c.name)), exr.read_exr(view_path(out["true"], 0, c.name))
        assert a.keys() == b.keys() and a["mask"].shape == (c.height, c.width)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{c.name} {k}")
        with OpenEXR.File(str(view_path(out["true"], 0, c.name)), header_only=True) as f:
            lo, hi = f.header()["dataWindow"]
        assert (tuple(lo), tuple(hi)) == ((x0, y0), (x0 + w - 1, y0 + h - 1))
    A, B = exr.read_exr(maps_path(out["false"], 0)), exr.read_exr(maps_path(out["true"], 0))
    assert A.keys() == B.keys() and (A["weight"] > 0).any()
    for k in A:  # crop positions rounded on their own grid: up to half the texels differed (specular 2e-5)
        np.testing.assert_array_equal(A[k], B[k], err_msg=k)


def test_a_new_window_size_compiles_no_new_recovery_kernel(wide_capture, monkeypatch):
    """Image sizes enter the Dr.Jit kernels as opaque inputs: a camera window of another size (each
    camera's and frame's differs) reuses the compiled image-map and merge kernels (as literals they
    recompiled each time: about 17 s of CPU a camera here, docs/SCALE.md). Dr.Jit's own
    scatter-reduction kernels (under 200 operations, tens of ms) still specialise on their sizes."""
    from diffcap.recover.photometric import fused

    if not fused.available():
        pytest.skip("Dr.Jit's LLVM backend is not available")
    import drjit as dr

    from diffcap.capture.layout import CaptureFolder
    from diffcap.capture.truth import TruthGeometry
    from diffcap.recover.cli import load_eval_preset
    from diffcap.recover.photometric import pipeline as pl
    from diffcap.recover.photometric.samples import Context

    cap = CaptureFolder(wide_capture)
    mesh = TruthGeometry(wide_capture)(0)
    cfg, _ = load_eval_preset("photometric_paper", ["merge.size=64", "layer='rgb'", "flow.method='none'"])
    ctx = Context.build(cap.dome, cfg.recovery)
    window = pl.face_window
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        compiled, launched = [], []
        for k in (0, 8):  # the window, then one 8 px smaller on every side
            monkeypatch.setattr(pl, "face_window", lambda c, m, s, k=k: (lambda w: (w[0] + k, w[1] + k, w[2] - 2 * k,
                                                                                      w[3] - 2 * k))(window(c, m, s)))
            dr.kernel_history()  # clears it
            pl.recover_frame(cap, 0, cfg, ctx, mesh)
            hist = [h for h in dr.kernel_history() if h.get("type") == dr.KernelType.JIT]
            launched.append(max((h["operation_count"] for h in hist), default=0))
            compiled.append([h["operation_count"] for h in hist if not h["cache_hit"]])
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert min(launched) > 5000, launched  # the recovery kernels ran (and were recorded) both times
    assert all(n < 200 for n in compiled[1]), compiled


def test_face_window_bounds():
    """The window holds every vertex's pixel plus its ring, on multiples of 16, clipped to the image;
    a mesh wholly outside the image gets the token window."""
    from types import SimpleNamespace

    from diffcap.recover.photometric.pipeline import face_window
    from diffcap.stage.cameras import Camera

    cam = Camera.pinhole(np.array([[100.0, 0, 63.5], [0, 100.0, 35.5], [0, 0, 1]]), np.eye(3), np.zeros(3), 128, 72)
    pts = np.array([[-0.1, -0.05, 1.0], [0.05, 0.1, 1.0], [0.0, 0.0, -1.0]])  # the last is behind the camera
    x0, y0, w, h = face_window(cam, SimpleNamespace(positions=pts), zbuffer_scale=0.5)
    xy = cam.project(pts[:2])
    ring = 2 + 4  # two pixels plus two z-buffer pixels at 1/2
    assert x0 % 16 == 0 and y0 % 16 == 0 and (x0 + w == 128 or (x0 + w) % 16 == 0) and (y0 + h == 72 or (y0 + h) % 16 == 0)
    assert x0 <= xy[:, 0].min() - ring and x0 + w - 1 >= xy[:, 0].max() + ring
    assert (x0, x0 + w, y0, y0 + h) == (32, 80, 16, 64)  # pixels 53.5..68.5 x 30.5..45.5, ring 6
    off = SimpleNamespace(positions=np.array([[5.0, 0.0, 1.0], [6.0, 0.1, 1.0]]))  # far to the right
    assert face_window(cam, off) == (0, 0, 16, 16)


def test_a_run_from_before_crop_resumes_as_whole_images(capture_dir, tmp_path, capsys):
    """A config.toml written before ``crop`` existed means whole images: such a folder resumes with
    ``--set crop=false`` and is refused, in one line, with the default."""
    out = tmp_path / "rec"
    args = ["recover", "photometric", str(capture_dir), "--out", str(out), "--preset", "photometric_sphere",
            "--geometry", "truth", "--set", "layer='rgb'", "--set", "merge.size=64"]
    assert main(args + ["--set", "crop=false"]) == 0
    cfg = out / "config.toml"
    cfg.write_text("".join(line for line in cfg.read_text().splitlines(True) if not line.startswith("crop ")))
    maps = out / "frames" / "f0000" / "maps.exr"
    stamp = maps.stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "crop" in err[0]
    assert main(args + ["--set", "crop=false"]) == 0
    assert maps.stat().st_mtime_ns == stamp  # resumed: the finished frame is kept
