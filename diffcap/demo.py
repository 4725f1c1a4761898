"""``diffcap demo``: the main job end to end on a small built-in example.

Runs, each into its own run folder under ``--out``:

1. ``stage show fastage``                      the dome, its polarizers, cameras and timing
2. ``synth performer performer_tiny``          a synthetic performer (ICT if found, else the built-in head)
3. ``synth capture capture_demo``              the rendered capture (fast renderer, polarized)
4. ``validate``                                photometric recovery + its errors against the rendered truth
5. ``recover geometry`` (geometry_demo)        multi-view stereo + template fit, errors vs truth
6. ``recover stabilize`` (stabilize_tiny)      temporal texture stabilization of the recovered maps
7. ``dataset build --recovered``               the neural asset's training set from the recovered data
8. ``train tiny`` + ``infer``                  the neural facial asset, trained and run on it

Every step is an ordinary CLI command (printed before it runs), so a user can rerun any of them.
A rerun of the demo resumes: steps whose run folder is complete are skipped.
"""
from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path



def _complete(folder: Path) -> bool:
    m = folder / "manifest.json"
    try:
        return json.loads(m.read_text()).get("status") == "complete"
    except (OSError, ValueError):
        return False


def _steps(out: Path, model: str) -> list[tuple[str, list[str], Path]]:
    o = lambda name: out / name  # noqa: E731
    return [
        ("stage", ["stage", "show", "fastage", "--out", str(o("stage"))], o("stage")),
        ("performer", ["synth", "performer", "performer_tiny", "--out", str(o("performer")), "--frames", "7",
                       "--model", model], o("performer")),
        ("capture", ["synth", "capture", "capture_demo", "--performer", str(o("performer")),
                     "--out", str(o("capture"))], o("capture")),
        ("validate", ["validate", str(o("capture")), "--out", str(o("validate")), "--no-sweeps",
                      "--set", "merge.size=256"], o("validate")),
        ("geometry", ["recover", "geometry", str(o("capture")), "--out", str(o("geometry")),
                      "--preset", "geometry_demo"], o("geometry")),
        ("stabilize", ["recover", "stabilize", str(o("validate") / "recovered"), "--out", str(o("stabilize")),
                       "--preset", "stabilize_tiny"], o("stabilize")),
        ("dataset", ["dataset", "build", "--recovered", str(o("geometry")), str(o("stabilize")),
                     "--capture", str(o("capture")), "--out", str(o("dataset")), "--set", "segment_length=2"],
         o("dataset")),
        ("train", ["train", "tiny", "--data", str(o("dataset")), "--out", str(o("train"))], o("train")),
        ("infer", ["infer", str(o("train") / "best.pt"), str(o("dataset")), "--out", str(o("infer"))], o("infer")),
    ]


def run(args) -> int:
    from .cli import main as cli_main
    from .performer.facemodel import resolve_model_path

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = args.model
    if model is None:
        p = resolve_model_path(None)
        model = p if (Path(p) / "generic_neutral_mesh.obj").is_file() else "builtin"
        print(f"[demo] face model: {model}", file=sys.stderr)
    summary = []
    for name, argv, folder in _steps(out, model):
        if args.only and name not in args.only:
            continue
        if _complete(folder) and not args.force:
            print(f"[demo] {name}: done already ({folder})", file=sys.stderr)
            continue
        print(f"[demo] {name}: diffcap {shlex.join(argv)}", file=sys.stderr)
        t0 = time.perf_counter()
        rc = cli_main(argv)
        dt = time.perf_counter() - t0
        if rc != 0:
            print(f"diffcap: error: demo step {name!r} failed (exit {rc})", file=sys.stderr)
            return rc
        summary.append((name, dt, folder))
    for name, dt, folder in summary:
        print(f"{name:<10} {dt:7.1f} s  {folder}")
    _print_metrics(out)
    return 0


def _print_metrics(out: Path) -> None:
    """One line per headline number of the demo's validation runs (read back from their metrics.json)."""
    import numpy as np

    v = out / "validate" / "metrics.json"
    if v.is_file():
        frames = json.loads(v.read_text())["frames"].values()
        n = [f["merged"]["normal_tangent_deg"]["mean"] for f in frames]
        a = [f["merged"]["albedo_rel"]["G"]["mean"] for f in frames]
        print(f"photometric (merged UV, mean over frames): normal error {np.mean(n):.2f} deg, "
              f"albedo |rel. error| (G) {100 * np.mean(a):.1f} %   [{v}]")
    g = out / "geometry" / "metrics.json"
    if g.is_file():
        err = [e["mean_mm"] for e in json.loads(g.read_text()).get("vertex_error", [])]
        if err:
            print(f"geometry: face-region vertex error {np.mean(err):.2f} mm mean over frames   [{g}]")
    e = out / "train" / "eval.csv"
    if e.is_file():
        import csv

        rows = list(csv.DictReader(e.open()))
        if rows and "geo_rmse_infer" in rows[-1]:
            r = rows[-1]
            print(f"neural asset (held-out, from single images): geometry-map RMSE {float(r['geo_rmse_infer']):.4f} "
                  f"vs mean shape {float(r['geo_rmse_mean_shape']):.4f}; texture L1 {float(r['tex_l1_infer']):.4f} "
                  f"vs neutral {float(r['tex_l1_neutral']):.4f}   [{e}]")


def register(groups) -> None:
    p = groups["_top"].add_parser("demo", help="the main job end to end on a small built-in example")
    p.add_argument("--out", default="runs/demo", help="output folder (one run folder per step)")
    p.add_argument("--model", default=None, help="face model folder, or 'builtin' (default: ICT if found, else builtin)")
    p.add_argument("--only", nargs="*", default=None, help="run only these steps")
    p.add_argument("--force", action="store_true", help="rerun steps that are complete")
    p.set_defaults(func=run)
