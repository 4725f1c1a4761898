"""The capture is a self-contained dataset: the recovery chain runs on what a real stage records.

A rendered capture is stripped of everything only a renderer knows (``performer.json``, the
``radiance``/``diffuse``/``specular`` layers, ``gt/``, ``frame.json``'s pointer to the performer's
textures), the performer run is moved away, and ``recover geometry`` -> ``recover photometric
--geometry`` -> ``recover stabilize`` -> ``dataset build --recovered`` -> ``train`` -> ``infer``
run to completion on it. A second check reads the imports: no module of the chain imports the
truth reader or the performer run.
"""
from __future__ import annotations

import ast
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from diffcap.cli import main
from diffcap.core import exr

ROOT = Path(__file__).resolve().parents[1] / "diffcap"
MV = ["mv09", "mv10", "mv11", "mv12", "mv13"]  # one row: stereo pairs of neighbours
TRUTH_MODULES = ("diffcap.capture.truth", "diffcap.performer.run")
# the one named switch: recover photometric --geometry truth (diffcap/recover/cli.py geometry_arg)
ALLOWED = {("recover/cli.py", "diffcap.capture.truth")}


def _imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports, at any depth (function-level too)."""
    pkg = ("diffcap." + ".".join(path.relative_to(ROOT).with_suffix("").parts)).rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def _chain_files() -> list[Path]:
    return sorted((ROOT / "recover").rglob("*.py")) + [ROOT / "dataset" / "from_recovered.py"]


def test_chain_imports_no_truth():
    found = []
    for p in _chain_files():
        rel = p.relative_to(ROOT).as_posix()
        for name in _imports(p):
            for t in TRUTH_MODULES:
                if (name == t or name.startswith(t + ".")) and (rel, t) not in ALLOWED:
                    found.append(f"{rel} imports {name}")
    assert found == []
    # the scan does see imports: the allowed one is found, and validation's are too
    assert "diffcap.capture.truth" in _imports(ROOT / "recover" / "cli.py")
    assert "diffcap.capture.truth" in _imports(ROOT / "validation" / "validate.py")


def _strip_truth(cap: Path) -> None:
    """Delete what only a renderer knows; keep what a stage records."""
    (cap / "performer.json").unlink()
    for d in cap.glob("frames/f*"):
        shutil.rmtree(d / "gt")
        info = json.loads((d / "frame.json").read_text())
        (d / "frame.json").write_text(json.dumps({k: v for k, v in info.items() if k == "frame"}))
        for p in list(d.glob("hs/*/*.exr")) + list(d.glob("mv/*.exr")):  # the recorded files hold rgb alone
            assert set(exr.read_exr(p)) == {"rgb.R", "rgb.G", "rgb.B"}, p
        shutil.rmtree(d / "truth")
    for p in cap.glob("frames/f*/previews/gt_*.png"):
        p.unlink()
    man = json.loads((cap / "manifest.json").read_text())
    (cap / "manifest.json").write_text(json.dumps({"frames": man["frames"]}))
    assert not list(cap.rglob("truth")) and not list(cap.rglob("gt"))


@pytest.fixture(scope="module")
def stripped(tmp_path_factory, mi_rgb):
    root = tmp_path_factory.mktemp("notruth")
    perf, cap = root / "perf", root / "cap"
    assert main(["synth", "performer", "performer_tiny", "--out", str(perf), "--seed", "0", "--set", "frames=3"]) == 0
    assert main(["synth", "capture", "capture_tiny", "--performer", str(perf), "--out", str(cap), "--frames", "0:2",
                 "--set", f"views.machine_vision={json.dumps(MV)}", "--set", "views.machine_vision_scale=0.0625",
                 "--set", "static=true"]) == 0
    shutil.copytree(cap, root / "cap_with_truth")  # for the validation test below
    _strip_truth(cap)
    shutil.move(perf, root / "perf_moved")  # nothing may find the performer run either
    return root


def test_chain_runs_on_a_capture_without_truth(stripped):
    r, cap = stripped, str(stripped / "cap")
    assert not list(Path(cap).rglob("gt")) and not (Path(cap) / "performer.json").exists()
    assert set(exr.read_exr(Path(cap) / "frames/f0001/hs/hs00/k03_gx_lat.exr")) == {"rgb.R", "rgb.G", "rgb.B"}
    assert main(["recover", "geometry", cap, "--out", str(r / "geo"), "--preset", "geometry_tiny",
                 "--set", f"geometry.views={json.dumps(MV)}", "--set", "geometry.neutral_iterations=5",
                 "--set", "geometry.fit.iterations=5"]) == 0
    assert main(["recover", "photometric", cap, "--geometry", str(r / "geo"), "--out", str(r / "pho"),
                 "--set", "merge.size=64", "--set", "flow.method=none"]) == 0
    man = json.loads((r / "pho" / "manifest.json").read_text())
    assert man["geometry"] == str((r / "geo").resolve()) and "GROUND_TRUTH_USED" not in man
    maps = exr.read_exr(r / "pho" / "frames" / "f0001" / "maps.exr")
    assert (maps["weight"] > 0).mean() > 0.05  # the recovered mesh puts the skin where the cameras see it
    assert main(["recover", "stabilize", str(r / "pho"), "--out", str(r / "stab"), "--preset", "stabilize_tiny",
                 "--set", "net.iterations=5"]) == 0
    assert main(["dataset", "build", "--recovered", str(r / "geo"), str(r / "stab"), "--capture", cap,
                 "--out", str(r / "ts"), "--set", "segment_length=1", "--set", f"views={json.dumps(MV)}"]) == 0
    from diffcap.capture.layout import CaptureFolder
    from diffcap.dataset.layout import TrainingSet
    from diffcap.stage.lighting import LightSpec

    ts = TrainingSet.open(r / "ts")  # the crops' light: the machine-vision slot's full-on pattern, with its dome
    assert ts.lights() == [LightSpec("dome", pattern="full", group="both")]
    assert ts.dome().config == CaptureFolder(cap).dome.config
    # the PBR render loss under those dome lights, for real, in stage 3
    assert main(["train", "tiny", "--data", str(r / "ts"), "--out", str(r / "train"),
                 "--set", "schedule.stage1_steps=4", "--set", "schedule.stage2_steps=4",
                 "--set", "schedule.stage3_steps=4", "--set", "schedule.eval_interval=4",
                 "--set", "schedule.log_interval=1", "--set", "loss.render=1.0", "--set", "render.size=16",
                 "--set", "render.spp=2"]) == 0
    with open(r / "train" / "metrics.csv") as f:
        import csv

        rend = [float(row["render.render"]) for row in csv.DictReader(f) if row["stage"] == "3"]
    assert len(rend) == 4 and all(np.isfinite(rend)) and min(rend) > 0, rend
    assert main(["infer", str(r / "train" / "best.pt"), str(r / "ts"), "--out", str(r / "infer")]) == 0
    for d in ("geo", "pho", "stab", "train", "infer"):
        assert json.loads((r / d / "manifest.json").read_text())["status"] == "complete", d
    idx = json.loads((r / "ts" / "index.json").read_text())
    assert idx["source"] == "recovered"


def test_truth_geometry_needs_the_truth(stripped, capsys):
    """``--geometry truth`` on a capture without a performer run: one line naming what is missing."""
    rc = main(["recover", "photometric", str(stripped / "cap"), "--geometry", "truth", "--out",
               str(stripped / "x"), "--set", "merge.size=32"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "performer.json: missing or unreadable" in err[0]


def test_validation_reads_the_truth_the_chain_did_not(stripped, capsys):
    """The truth enters where the comparison is made: ``validate`` on the unstripped copy measures the
    geometry and stabilization runs made without it."""
    r = stripped
    shutil.move(r / "perf_moved", r / "perf")  # the performer run back where performer.json points
    try:
        assert main(["validate", str(r / "cap_with_truth"), "--geometry-run", str(r / "geo"), "--stabilized",
                     str(r / "stab"), "--out", str(r / "val")]) == 0
    finally:
        shutil.move(r / "perf", r / "perf_moved")
    g = json.loads((r / "val" / "geometry" / "geometry_metrics.json").read_text())
    # 5 views of 162x128, 5 fit iterations: measured 2.06 / 2.65 mm mean, 0.27 deg / 0.92 mm pose at frame 1
    assert [row["frame"] for row in g["vertex_error"]] == [0, 1]
    assert all(row["mean_mm"] < 4.0 for row in g["vertex_error"]), g["vertex_error"]
    p0, p1 = g["pose_error"]
    assert p0["rot_err_deg"] < 1e-6 and p0["trans_err_mm"] < 1e-6  # the neutral frame defines the pose origin
    assert p1["rot_err_deg"] < 1.0 and p1["trans_err_mm"] < 2.0
    s = json.loads((r / "val" / "stabilize" / "stabilize_metrics.json").read_text())
    # Phi must not damage maps that are already aligned (measured: albedo G 0.097 -> 0.097, 0.100 -> 0.100;
    # tangent normal 8.6 -> 8.5, 9.4 -> 8.7 deg)
    for row in s["frames"]:
        b, a = row["input"], row["stabilized"]
        assert b["albedo_rel_G"] < 0.15 and abs(a["albedo_rel_G"] - b["albedo_rel_G"]) < 0.01, row
        assert a["normal_tangent_deg"] < b["normal_tangent_deg"] + 0.5, row
