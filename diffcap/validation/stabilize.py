"""Stabilization validation: a ``diffcap recover stabilize`` run's maps against the performer's
textures, next to the same errors of its input (the ``recover photometric`` maps it warped).

Phi aligns each frame's recovered textures to the neutral frame's UV placement, which in a
synthetic capture is the performer's own UV layout, so the truth of frame f's stabilized maps is
the performer's maps rendered in frame f (:meth:`diffcap.capture.truth.CaptureTruth.maps`). Writes
``stabilize_metrics.json``: per frame, tangent-normal error (deg) and albedo / specular |rel| of
the maps before (``input``) and after (``stabilized``) Phi, on the skin texels both cover.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..capture.truth import CaptureTruth
from ..core.atomic import write_text
from ..core.errors import InputError
from ..recover import mapfiles
from .validate import ValidateConfig, texel_mask, uv_metrics


def _summary(m: dict) -> dict:
    return {"normal_tangent_deg": m["normal_tangent_deg"]["mean"], "albedo_rel_G": m["albedo_rel"]["G"]["mean"],
            "specular_rel": m["specular_rel"]["mean"], "coverage": m["coverage"]}


def validate_stabilized(capture_dir, stabilized_dir, out, parts=("skin",), cfg: ValidateConfig = ValidateConfig()) -> dict:
    """Errors of stabilized maps and of their input vs the truth; writes ``OUT/stabilize_metrics.json``."""
    cap = CaptureTruth(capture_dir)
    sdir = Path(stabilized_dir)
    try:
        rec = Path(json.loads((sdir / "manifest.json").read_text())["recovered"])
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{sdir}: not a 'recover stabilize' output ({exc})") from None
    run = cap.performer()
    frames = mapfiles.map_frames(sdir)
    if not frames:
        raise InputError(f"{sdir}: no frames/fNNNN/maps.exr")
    mask = None
    rows = []
    for f in frames:
        after = mapfiles.read_maps(sdir, f, require=("albedo", "specular", "normal_tangent", "weight"))
        before = mapfiles.read_maps(rec, f, require=("albedo", "specular", "normal_tangent", "weight"))
        if mask is None:
            mask = texel_mask(cap.mesh(f, run), after["albedo"].shape[0], parts)
        truth = cap.maps(f, run)
        both = (after["weight"] > 0) & (before["weight"] > 0)
        for m in (after, before):
            m["weight"] = both.astype("float32")
        rows.append({"frame": f, "input": _summary(uv_metrics(before, truth, mask, cfg)[0]),
                     "stabilized": _summary(uv_metrics(after, truth, mask, cfg)[0])})
    m = {"stabilized": str(sdir.resolve()), "input": str(rec.resolve()), "frames": rows}
    write_text(Path(out) / "stabilize_metrics.json", json.dumps(m, indent=1))
    return m
