"""The capture dataset: resume after SIGKILL is byte-identical, check catches damage, bad input,
subframes at their own times."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diffcap.core import exr

ENV = dict(os.environ, DIFFCAP_NO_PROGRESS="1")


def _cli(*args, check=False):
    return subprocess.run([sys.executable, "-m", "diffcap", *map(str, args)], capture_output=True, text=True,
                          env=ENV, check=check)


class _Result:
    def __init__(self, returncode, stderr):
        self.returncode, self.stderr = returncode, stderr


def _main(capsys, *args):
    """The CLI in-process (saves the ~3 s import of a subprocess); stderr as the user sees it."""
    from diffcap.cli import main

    capsys.readouterr()
    rc = main([str(a) for a in args])
    return _Result(rc, capsys.readouterr().err)


@pytest.fixture(scope="module")
def performer_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("perf") / "run"
    _cli("synth", "performer", "performer_tiny", "--out", out, "--seed", "0", "--frames", ":3", check=True)
    return out


CAPTURE = ("capture_tiny", "--frames", "0:2", "--set", "static=true")


@pytest.fixture(scope="module")
def full_capture(performer_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("capA") / "cap"
    r = _cli("synth", "capture", *CAPTURE, "--performer", performer_dir, "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def test_layout_and_channels(full_capture):
    root = full_capture
    sched = json.loads((root / "schedule.json").read_text())
    assert len(sched) == 38
    f0 = root / "frames" / "f0000"
    hs = sorted((f0 / "hs" / "hs00").glob("*.exr"))
    assert [p.stem for p in hs] == sorted(s["name"] for s in sched)
    ch = exr.read_exr(hs[0])
    assert sorted(ch) == ["rgb.B", "rgb.G", "rgb.R"]  # the recorded file holds what the camera records only
    truth = f0 / "truth" / "hs" / "hs00" / hs[0].name  # and the rendered truth its own file
    ch = exr.read_exr(truth)
    assert sorted(ch) == sorted(f"{layer}.{c}" for layer in ("radiance", "diffuse", "specular") for c in "RGB")
    rad = exr.layer(ch, "radiance")
    assert np.allclose(rad, exr.layer(ch, "diffuse") + exr.layer(ch, "specular"), atol=1e-6)
    assert exr.read_metadata(truth) == exr.read_metadata(hs[0])
    assert sorted(p.name for p in (f0 / "truth" / "mv").glob("*.exr")) == sorted(p.name for p in (f0 / "mv").glob("*.exr"))
    meta = exr.read_metadata(hs[0])
    assert meta["k"] == sched[0]["k"] and meta["analyzer_deg"] == 90.0 and meta["bit_depth"] == 12
    gt = exr.read_exr(f0 / "gt" / "hs00.exr")
    for name in ("alpha", "depth", "specular", "roughness", "part", "albedo.R", "normal.X", "position.Z", "uv.U"):
        assert name in gt
    man = json.loads((root / "manifest.json").read_text())
    assert man["status"] == "complete" and man["frames"] == [0, 1]
    assert "frames/f0001/mv/mv11.exr" in man["outputs"]


def test_resume_after_sigkill_is_byte_identical(full_capture, performer_dir, tmp_path):
    out = tmp_path / "capB"
    cmd = [sys.executable, "-m", "diffcap", "synth", "capture", *CAPTURE, "--performer", str(performer_dir),
           "--out", str(out)]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    f1 = out / "frames" / "f0001"
    t0 = time.time()
    while time.time() - t0 < 120 and proc.poll() is None:
        if f1.is_dir() and any(p.is_file() for p in f1.rglob("*")):
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (f1 / "frame.json").exists(), "the kill came too late to interrupt frame 1"
    (f1 / "hs").mkdir(parents=True, exist_ok=True)
    (f1 / "hs" / ".k00.abc.tmp.exr").write_bytes(b"half-written")    # what a killed writer leaves
    r = _cli("synth", "check", out)
    assert r.returncode == 2
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a, b = _files(full_capture), _files(out)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
    ma = json.loads((full_capture / "manifest.json").read_text())
    mb = json.loads((out / "manifest.json").read_text())
    assert ma["outputs"] == mb["outputs"]
    assert _cli("synth", "check", out).returncode == 0


def test_check_catches_corruption(full_capture, tmp_path, capsys):
    c = tmp_path / "capC"
    shutil.copytree(full_capture, c)
    assert _main(capsys, "synth", "check", c).returncode == 0
    bad = c / "frames" / "f0001" / "hs" / "hs00" / "k05_gx_lon.exr"
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    gone = c / "frames" / "f0000" / "gt" / "mv11.exr"
    gone.unlink()
    trunc = c / "calibration.yml"
    trunc.write_text(trunc.read_text()[:50])
    r = _main(capsys, "synth", "check", c)
    assert r.returncode == 2
    assert f"{bad}: checksum mismatch" in r.stderr
    assert f"{gone}: missing" in r.stderr
    assert "calibration.yml" in r.stderr
    assert "3 problem(s)" in r.stderr or "problem(s)" in r.stderr


def test_truth_layers_of_a_format_1_capture_still_read(full_capture, tmp_path):
    """Captures written before the recorded and truth files were split (``diffcap.capture/1``)
    kept every layer in the recorded file; the truth reader finds them there when ``truth/`` is
    absent, and recovery's reader still refuses them."""
    from diffcap.capture.layout import CaptureFolder
    from diffcap.capture.truth import CaptureTruth
    from diffcap.core.errors import InputError

    c = tmp_path / "old"
    shutil.copytree(full_capture, c)
    cam = CaptureTruth(full_capture).hs[0]
    new = {layer: CaptureTruth(full_capture).subframe(0, cam, 3, layer) for layer in ("rgb", "radiance")}
    new["parts"] = CaptureTruth(full_capture).components(0, cam, "gx", "lat")
    for d in c.glob("frames/f*"):
        for t in d.glob("truth/**/*.exr"):
            rec = d / t.relative_to(d / "truth")
            layers = {**exr.read_layers(rec, {"rgb": "RGB"}), **exr.read_layers(t, {k: "RGB" for k in ("radiance", "diffuse", "specular")})}
            exr.write_exr(rec, layers, metadata=exr.read_metadata(rec))
        shutil.rmtree(d / "truth")
    old = CaptureTruth(c)
    for layer in ("rgb", "radiance"):
        assert np.array_equal(old.subframe(0, cam, 3, layer), new[layer])
    assert all(np.array_equal(a, b) for a, b in zip(old.components(0, cam, "gx", "lat"), new["parts"]))
    with pytest.raises(InputError, match="rendered truth, not a recording"):
        CaptureFolder(c).subframe(0, cam, 3, "radiance")
    # the checker takes the old format as it was written: frame.json lists no truth/ twins
    from diffcap.capture.dataset import check
    from diffcap.core.runfolder import sha256_file

    for d in c.glob("frames/f*"):
        info = json.loads((d / "frame.json").read_text())
        info["files"] = {r: sha256_file(d / r) for r in info["files"] if not r.startswith("truth/")}
        (d / "frame.json").write_text(json.dumps(info))
    man = json.loads((c / "manifest.json").read_text())
    (c / "manifest.json").write_text(json.dumps({**man, "format": "diffcap.capture/1"}))
    assert check(c) == []
    rec = sorted((c / "frames/f0000/hs/hs00").glob("*.exr"))[0]
    exr.write_exr(rec, exr.read_layers(rec, {"rgb": "RGB"}), metadata=exr.read_metadata(rec))  # radiance lost
    info = json.loads((c / "frames/f0000/frame.json").read_text())
    info["files"][rec.relative_to(c / "frames/f0000").as_posix()] = sha256_file(rec)
    (c / "frames/f0000/frame.json").write_text(json.dumps(info))
    assert check(c) == [f"{rec}: missing layer(s) radiance"]


def test_check_wants_the_recorded_file_alone_and_its_truth_twin(full_capture, performer_dir, tmp_path, capsys):
    from diffcap.capture.dataset import check
    from diffcap.core.runfolder import sha256_file

    c = tmp_path / "c"
    shutil.copytree(full_capture, c)
    d = c / "frames" / "f0001"
    rec = sorted((d / "hs" / "hs00").glob("*.exr"))[5]
    twin = d / "truth" / rec.relative_to(d)
    both = {**exr.read_layers(rec, {"rgb": "RGB"}), **exr.read_layers(twin, {"radiance": "RGB"})}
    exr.write_exr(rec, both, metadata=exr.read_metadata(rec))
    info = json.loads((d / "frame.json").read_text())
    info["files"][rec.relative_to(d).as_posix()] = sha256_file(rec)
    mv_twin = "truth/mv/mv11.exr"
    del info["files"][mv_twin]
    (d / "frame.json").write_text(json.dumps(info))
    assert sorted(check(c)) == sorted([f"{rec}: holds radiance beside the recorded 'rgb' (their place is "
                                       f"truth/{rec.relative_to(d).as_posix()})", f"{d / mv_twin}: missing from frame.json"])
    # a format-1 folder is read and checked, not resumed into
    man = json.loads((c / "manifest.json").read_text())
    (c / "manifest.json").write_text(json.dumps({**man, "format": "diffcap.capture/1"}))
    r = _main(capsys, "synth", "capture", *CAPTURE, "--performer", performer_dir, "--out", c)
    assert r.returncode == 2 and "format 'diffcap.capture/1'" in r.stderr and "new --out" in r.stderr


def test_recorded_compression_changes_the_file_not_the_pixels(performer_dir, full_capture, tmp_path):
    import OpenEXR

    out = tmp_path / "rle"
    r = _cli("synth", "capture", *CAPTURE, "--performer", performer_dir, "--out", out, "--frames", "0:1",
             "--set", "recorded_compression=rle")
    assert r.returncode == 0, r.stderr
    rel = sorted((full_capture / "frames/f0000/hs/hs00").glob("*.exr"))[3].relative_to(full_capture)

    def compression(p):
        with OpenEXR.File(str(p), header_only=True) as f:
            return f.header()["compression"]

    assert compression(out / rel) == OpenEXR.RLE_COMPRESSION
    assert compression(full_capture / rel) == OpenEXR.ZIP_COMPRESSION
    a, b = (exr.read_layers(root / rel, {"rgb": "RGB"})["rgb"] for root in (out, full_capture))
    assert np.array_equal(a, b)
    t = Path("frames/f0000/truth") / rel.relative_to("frames/f0000")
    assert (out / t).read_bytes() == (full_capture / t).read_bytes()  # the truth stays ZIP, same bytes


def test_bad_input_is_one_line(performer_dir, tmp_path, full_capture, capsys):
    r = _main(capsys, "synth", "capture", "capture_tiny", "--performer", tmp_path / "nope", "--out", tmp_path / "o")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "performer.json" in r.stderr
    r = _main(capsys, "synth", "capture", "capture_tiny", "--performer", performer_dir, "--out", tmp_path / "o2",
             "--frames", "0:9")
    assert r.returncode == 2 and "frame" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "o2" / "frames").exists()
    r = _main(capsys, "synth", "capture", "capture_tiny", "--performer", performer_dir, "--out", full_capture,
             "--frames", "0:2", "--set", "spp=3", "--set", "static=true")
    assert r.returncode == 2 and "holds a capture with another config (spp: " in r.stderr, r.stderr  # names the key
    r = _main(capsys, "synth", "capture", "capture_tiny", "--performer", performer_dir, "--out", tmp_path / "o3",
             "--set", "views.high_speed=['hs99']")
    assert r.returncode == 2 and "hs99" in r.stderr
    r = _main(capsys, "synth", "check", tmp_path / "missing")
    assert r.returncode == 2


def test_subframes_at_their_own_times(performer_dir):
    """A moving subframe equals a static render at that subframe's time; static ones all equal."""
    from diffcap.capture.content import performer_source
    from diffcap.capture.fast import render_subframes
    from diffcap.core import mitsuba_env
    from diffcap.performer.run import PerformerRun
    from diffcap.stage.dome import load_dome
    from diffcap.stage.schedule import subframes

    mitsuba_env.init("rgb")
    dome = load_dome("fastage_small")
    cam = dome.camera("hs00").scaled(48 / 4096)
    src = performer_source(PerformerRun.open(performer_dir))
    subs = [s for s in subframes(dome) if s.index in (0, 36)]
    assert all(s.spec.pattern == "full" and s.spec.group == "both" for s in subs)
    start = 1 / 24
    moving = render_subframes(dome, cam, src, subs, frame_start=start, spp=2)
    static = render_subframes(dome, cam, src, subs, frame_start=start, static=True, spp=2)
    at36 = render_subframes(dome, cam, src, subs[1:], frame_start=start + subs[1].time_offset, static=True, spp=2)
    n0, n36 = subs[0].name, subs[1].name
    assert np.array_equal(static[n0], static[n36])
    assert np.array_equal(moving[n0], static[n0])
    assert np.array_equal(moving[n36], at36[n36])
    assert np.abs(moving[n36] - moving[n0]).max() > 0.05 * moving[n0].max()   # the face moved in 39 ms


@pytest.mark.slow
def test_reference_renderer_dataset(performer_dir, tmp_path):
    """--renderer reference writes a complete, checkable dataset (slow: ~2 min for one frame)."""
    out = tmp_path / "capR"
    r = _cli("synth", "capture", "capture_tiny", "--performer", performer_dir, "--out", out, "--frames", "0:1",
             "--renderer", "reference", "--set", "static=true", "--set", "reference_spp=8", "--set", "components=false")
    assert r.returncode == 0, r.stderr
    assert _cli("synth", "check", out).returncode == 0


def test_reference_renderer_refuses_non_square_pixels(performer_dir, tmp_path, capsys):
    r = _main(capsys, "synth", "capture", "capture_tiny", "--performer", performer_dir, "--out", tmp_path / "o",
              "--renderer", "reference", "--set", "views.machine_vision_scale=0.0185")
    assert r.returncode == 2 and "non-square" in r.stderr and "mv11" in r.stderr
