"""``diffcap demo``: the main job end to end on a small built-in example.

Runs, each into its own run folder under ``--out``; first the honest chain, which reads only what
a real stage records (the capture's ``rgb`` images, calibration, schedule, dome) and the face template:

1. ``stage show fastage``                      the dome, its polarizers, cameras and timing
2. ``synth performer performer_tiny``          a synthetic performer (ICT if found, else the built-in head)
3. ``synth capture capture_demo``              the rendered capture (fast renderer, polarized)
4. ``recover geometry`` (geometry_demo)        multi-view stereo + template fit
5. ``recover photometric --geometry``          albedo, specular, normal maps on the recovered meshes
6. ``recover stabilize`` (stabilize_tiny)      temporal texture stabilization of the recovered maps
7. ``dataset build --recovered``               the neural asset's training set from the recovered data
8. ``train tiny`` + ``infer``                  the neural facial asset, trained and run on it

then validation against the rendered truth (the only steps that read it):

9. ``validate --geometry-run --stabilized``   geometry: vertex and pose errors; stabilized maps vs truth
10. ``validate --recovered``                   photometric maps made on the recovered geometry
11. ``validate --geometry truth``              the same recovery on the ground-truth meshes, so the cost of
                                               geometry error on the maps shows next to it

Every step is an ordinary CLI command (printed before it runs), so a user can rerun any of them.
A rerun of the demo resumes: steps whose run folder is complete are skipped. ``--out`` is itself a
run folder (kind ``demo``, its config the face model) holding one run folder per step; ``--force``
passes ``--force`` to every step, which then replaces its folder.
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
        ("performer", ["synth", "performer", "performer_tiny", "--out", str(o("performer")), "--frames", ":7",
                       "--model", model], o("performer")),
        ("capture", ["synth", "capture", "capture_demo", "--performer", str(o("performer")),
                     "--out", str(o("capture"))], o("capture")),
        ("geometry", ["recover", "geometry", str(o("capture")), "--out", str(o("geometry")),
                      "--preset", "geometry_demo", "--template", model], o("geometry")),
        ("photometric", ["recover", "photometric", str(o("capture")), "--geometry", str(o("geometry")),
                         "--out", str(o("photometric")), "--set", "merge.size=256"], o("photometric")),
        ("stabilize", ["recover", "stabilize", str(o("photometric")), "--out", str(o("stabilize")),
                       "--preset", "stabilize_tiny"], o("stabilize")),
        ("dataset", ["dataset", "build", "--recovered", str(o("geometry")), str(o("stabilize")),
                     "--capture", str(o("capture")), "--out", str(o("dataset")), "--set", "segment_length=2"],
         o("dataset")),
        ("train", ["train", "tiny", "--data", str(o("dataset")), "--out", str(o("train"))], o("train")),
        ("infer", ["infer", str(o("train") / "best.pt"), str(o("dataset")), "--out", str(o("infer"))], o("infer")),
        ("validate_geometry", ["validate", str(o("capture")), "--geometry-run", str(o("geometry")),
                               "--stabilized", str(o("stabilize")), "--out", str(o("validate_geometry"))],
         o("validate_geometry") / "stabilize"),
        ("validate", ["validate", str(o("capture")), "--recovered", str(o("photometric")), "--out",
                      str(o("validate")), "--no-sweeps", "--set", "merge.size=256"], o("validate")),
        ("validate_truth_geometry", ["validate", str(o("capture")), "--geometry", "truth", "--out",
                                     str(o("validate_truth_geometry")), "--no-sweeps", "--set", "merge.size=256"],
         o("validate_truth_geometry")),
    ]


def run(args) -> int:
    from .cli import main as cli_main
    from .core.errors import InputError
    from .core.runfolder import RunFolder
    from .performer.facemodel import resolve_model_path

    out = Path(args.out)
    names = [name for name, _, _ in _steps(out, "builtin")]
    unknown = [n for n in (args.only or ()) if n not in names]
    if unknown or args.only == []:
        raise InputError(f"demo --only {' '.join(unknown) or '(nothing)'}: the steps are {', '.join(names)}")
    model = args.model
    if model is None:
        p = resolve_model_path(None)
        model = p if (Path(p) / "generic_neutral_mesh.obj").is_file() else "builtin"
        print(f"[demo] face model: {model}", file=sys.stderr)
    demo_run = RunFolder(out, "demo", {"model": str(model)}, force=args.force, resumable=True)
    summary = []
    for name, argv, folder in _steps(out, model):
        if args.only and name not in args.only:
            continue
        if _complete(folder) and not args.force:
            print(f"[demo] {name}: done already ({folder})", file=sys.stderr)
            continue
        argv = argv + (["--force"] if args.force else [])
        print(f"[demo] {name}: diffcap {shlex.join(argv)}", file=sys.stderr)
        t0 = time.perf_counter()
        rc = cli_main(argv)
        dt = time.perf_counter() - t0
        if rc != 0:
            print(f"diffcap: error: demo step {name!r} failed (exit {rc})", file=sys.stderr)
            return rc
        summary.append((name, dt, folder))
    demo_run.finish()
    for name, dt, folder in summary:
        print(f"{name:<10} {dt:7.1f} s  {folder}")
    _print_metrics(out)
    return 0


def _photometric_line(path: Path) -> str | None:
    if not path.is_file():
        return None
    import numpy as np

    frames = json.loads(path.read_text())["frames"].values()
    n = np.mean([f["merged"]["normal_tangent_deg"]["mean"] for f in frames])
    a = np.mean([f["merged"]["albedo_rel"]["G"]["mean"] for f in frames])
    s = np.mean([f["merged"]["specular_rel"]["mean"] for f in frames])
    return f"normal error {n:5.2f} deg, albedo |rel. error| (G) {100 * a:5.1f} %, specular |rel. error| {100 * s:5.1f} %"


def _print_metrics(out: Path) -> None:
    """The headline numbers of the demo's validation runs (read back from their metrics files)."""
    import numpy as np

    g = out / "validate_geometry" / "geometry" / "geometry_metrics.json"
    if g.is_file():
        m = json.loads(g.read_text())
        rot = np.mean([p["rot_err_deg"] for p in m["pose_error"]])
        print(f"geometry (recovered vs truth, mean over frames): face-region vertex error {m['summary']['mean_mm']:.2f} mm "
              f"(p95 {m['summary']['p95_mm']:.2f} mm), pose error {rot:.3f} deg   [{g}]")
    st = out / "validate_geometry" / "stabilize" / "stabilize_metrics.json"
    if st.is_file():
        fr = json.loads(st.read_text())["frames"]
        b = np.mean([r["input"]["albedo_rel_G"] for r in fr])
        a = np.mean([r["stabilized"]["albedo_rel_G"] for r in fr])
        print(f"stabilization (maps vs truth, mean over frames): albedo |rel. error| (G) {100 * b:.1f} % before Phi, "
              f"{100 * a:.1f} % after   [{st}]")
    rows = [("recovered geometry", out / "validate" / "metrics.json"),
            ("truth geometry    ", out / "validate_truth_geometry" / "metrics.json")]
    lines = [(name, _photometric_line(p), p) for name, p in rows]
    if any(line for _, line, _ in lines):
        print("photometric (merged UV maps vs truth, mean over frames):")
        for name, line, p in lines:
            if line:
                print(f"  on {name}: {line}   [{p}]")
    e = out / "train" / "metrics.json"
    if e.is_file():
        r = json.loads(e.read_text()).get("test") or {}
        if "geo_rmse_infer" in r:
            print(f"neural asset (test split, from single images): geometry-map RMSE {r['geo_rmse_infer']:.4f} "
                  f"vs mean shape {r['geo_rmse_mean_shape']:.4f}; texture L1 {r['tex_l1_infer']:.4f} "
                  f"vs neutral {r['tex_l1_neutral']:.4f}   [{e}]")


def register(groups) -> None:
    p = groups["_top"].add_parser("demo", help="the main job end to end on a small built-in example")
    p.add_argument("--out", default="runs/demo", help="output folder (one run folder per step)")
    p.add_argument("--model", default=None, help="face model folder, or 'builtin' (default: ICT if found, else builtin)")
    p.add_argument("--only", nargs="*", default=None, metavar="STEP",
                   help="run only these steps: " + " ".join(n for n, _, _ in _steps(Path("runs/demo"), "builtin")))
    p.add_argument("--force", action="store_true",
                   help="start again: remove OUT's contents, then run every step with --force")
    p.set_defaults(func=run)
