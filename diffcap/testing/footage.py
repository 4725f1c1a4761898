"""Footage rendered by diffcap with a known camera: the video-driven and retargeting tests' input.

:func:`render_footage` renders a performer run (world-frame, posed meshes; duck-typed: ``mesh(f)``,
``maps(f)``, ``neutral_mesh()``, optional ``landmark_ids()``, else ``dataset build``'s default
landmarks) from one fixed camera with Mitsuba and writes a video (lossless FFV1 AVI by default) or
a PNG folder plus the calibration sidecar (:mod:`diffcap.apps.footage`). The caller sets the Mitsuba variant.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..apps.footage import Calibration, calibration_path, write_calibration
from ..core import preview
from ..dataset import crops
from ..dataset.from_truth import default_landmarks
from ..dataset.layout import PointLight
from ..stage.cameras import Camera


def phone_camera(centre=(0.04, 0.03, 0.45), target=(0.0, 0.0, 0.05), fov: float = 45.0, size: int = 128) -> Camera:
    """A wide-angle, close, slightly off-axis camera (a phone held in front of the face)."""
    return crops.look_at_camera(np.asarray(centre), np.asarray(target), fov, size)


def render_footage(run, out: str | Path, camera: Camera, frames: Sequence[int],
                   lights: Sequence[PointLight] = crops.DEFAULT_LIGHTS, spp: int = 8, crop_extent: float = 0.25,
                   as_folder: bool = False, fourcc: str = "FFV1") -> Path:
    """Render ``frames`` of ``run`` from ``camera``; returns the video file (or PNG folder) path."""
    out = Path(out)
    imgs = []
    for k, f in enumerate(frames):
        mesh = run.mesh(f)
        P, F, UV, N, _ = mesh.render_arrays()
        img, _ = crops.render_crops(P, F, UV, run.maps(f).albedo, {"c": camera}, lights, spp=spp, seed=k, normals=N)
        imgs.append(preview.linear_to_srgb8(np.clip(img["c"], 0, 1)))
    if as_folder:
        out.mkdir(parents=True, exist_ok=True)
        for k, im in enumerate(imgs):
            preview.write_png(out / f"frame_{k:05d}.png", im)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        vw = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*fourcc), 24.0, (camera.width, camera.height))
        for im in imgs:
            vw.write(cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        vw.release()
    neutral = run.neutral_mesh()
    lm = run.landmark_ids() if hasattr(run, "landmark_ids") else default_landmarks(neutral)  # as dataset build
    centre = neutral.positions[lm].mean(0).astype(np.float64)
    write_calibration(calibration_path(out), Calibration(camera, centre, crop_extent))
    return out
