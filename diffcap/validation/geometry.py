"""Geometry validation: a ``diffcap recover geometry`` run against the performer's truth.

Reads the run's fitted positions (``fNNNN.npz``) and poses (``frames/fNNNN/fit.json``) and the
truth behind the capture (:class:`diffcap.capture.truth.CaptureTruth`: the performer's mesh and
head pose at each frame's machine-vision slot). Writes ``geometry_metrics.json`` (per-frame
face-region vertex error in mm: mean, p95, max; pose error in degrees and mm relative to the
neutral frame) and ``figures/geometry_error.png``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..capture.truth import CaptureTruth
from ..core.atomic import atomic_path, write_text
from ..core.errors import InputError
from ..performer.facemodel import load_face_model
from ..recover.geometry.pipeline import face_region, vertex_error
from ..recover.geometry.pose import pose_error
from ..recover.geometry.run import fitted_template, positions_path, read_fit


def validate_geometry(capture_dir, geometry_dir, out) -> dict:
    """Errors of a geometry run vs the truth; writes ``OUT/geometry_metrics.json`` and a figure."""
    cap = CaptureTruth(capture_dir)
    gdir = Path(geometry_dir)
    try:
        gmeta = json.loads((gdir / "metrics.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{gdir}: not a 'recover geometry' output ({exc})") from None
    run = cap.performer()
    model = load_face_model(fitted_template(gdir))
    region = face_region(model)
    nf = int(gmeta["neutral_frame"])
    neutral_pose = run.performance.pose_at(cap.frame_time(nf))
    rows, poses = [], []
    for f in gmeta["frames"]:
        est = np.load(positions_path(gdir, f))["positions"]
        truth = cap.mesh(f, run).positions
        if truth.shape != est.shape:
            raise InputError(f"{positions_path(gdir, f)}: {est.shape[0]} vertices, the performer's mesh has "
                             f"{truth.shape[0]} (fit with the performer's face model: --template)")
        fit = read_fit(gdir, f)
        rows.append({"frame": f, **vertex_error(est, truth, region), "fit_rms_mm": fit["fit_rms_mm"]})
        poses.append({"frame": f, **pose_error(fit["R"], fit["t"], run.performance.pose_at(cap.frame_time(f)),
                                               neutral_pose)})
    m = {"geometry": str(gdir.resolve()), "vertex_error": rows, "pose_error": poses,
         "summary": {"mean_mm": float(np.mean([r["mean_mm"] for r in rows])),
                     "p95_mm": float(np.mean([r["p95_mm"] for r in rows]))}}
    out = Path(out)
    write_text(out / "geometry_metrics.json", json.dumps(m, indent=1))
    error_curve_png(out / "figures" / "geometry_error.png", rows)
    return m


def error_curve_png(path: Path, rows: list[dict]) -> None:
    """Per-frame mean and p95 vertex error (mm) as a PNG line plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fr = [r["frame"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3), dpi=100)
    ax.plot(fr, [r["mean_mm"] for r in rows], "o-", label="mean")
    ax.plot(fr, [r["p95_mm"] for r in rows], "s--", label="95th pct")
    ax.set_title("recovered geometry vs performer truth")
    ax.set_xlabel("frame")
    ax.set_ylabel("face-region vertex error (mm)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
