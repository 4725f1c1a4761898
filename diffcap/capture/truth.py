"""The rendered truth beside a synthetic capture: for validation and evaluation only.

A capture written by ``diffcap synth capture`` carries, besides what a real stage records
(:class:`diffcap.capture.layout.CaptureFolder`), what only a renderer knows
(docs/CAPTURE_LAYOUT.md): the ``radiance``/``diffuse``/``specular`` layers of every image,
``frames/fNNNN/gt/<camera>.exr``, ``frame.json``'s ``performer_maps_frame``, and
``performer.json`` naming the performer run (its meshes, poses and PBR maps).
:class:`CaptureTruth` reads them. The recovery chain (``diffcap recover``, ``dataset build
--recovered``) never imports this module (tests/test_recover_no_truth.py checks both the imports
and a capture stripped of all of it); the one exception is ``recover photometric --geometry
truth``, an explicit switch whose outputs say so.
"""
from __future__ import annotations

import json

import numpy as np

from ..core import exr
from ..core.errors import InputError
from ..stage.schedule import subframes
from .dataset import GT_COMPONENTS
from .layout import RECORDED, TRUTH_LAYERS, CaptureFolder, subframe_rel

TRUTH_GEOMETRY_NOTE = "GROUND-TRUTH GEOMETRY (--geometry truth): the performer's meshes, not recovered ones"
"""The line a run made with ground-truth geometry starts its manifest and reports with."""


class CaptureTruth(CaptureFolder):
    """A capture folder with its rendered truth (every image layer, ``gt/``, the performer run)."""

    layers = (RECORDED,) + TRUTH_LAYERS

    def components(self, f: int, camera, pattern: str, group: str) -> tuple[np.ndarray, np.ndarray]:
        """(diffuse, specular) float32 (H, W, 3) parts of the first subframe with (pattern, group)
        (captures written with ``components = true``)."""
        k = next((s.index for s in subframes(self.dome) if s.spec.pattern == pattern and s.spec.group == group), None)
        if k is None:
            raise InputError(f"{self.root}: the schedule has no subframe with pattern {pattern!r} in group {group!r}")
        p = self._image_path(f, subframe_rel(camera.name, subframes(self.dome)[k].name), "diffuse")
        L = exr.read_layers(p, {"diffuse": "RGB", "specular": "RGB"})
        return L["diffuse"], L["specular"]

    def gt(self, f: int, camera) -> dict[str, np.ndarray]:
        """Ground-truth buffers of one camera (alpha, albedo, specular, roughness, normal, geo_normal,
        position, depth, part; vectors world frame)."""
        p = self.frame_dir(f) / "gt" / f"{camera.name}.exr"
        ch = exr.read_exr(p)
        out = {}
        for name in ("alpha", "albedo", "specular", "roughness", "normal", "geo_normal", "position", "depth", "part"):
            a = exr.layer(ch, name, GT_COMPONENTS[name], source=p)
            out[name] = a[..., 0] if a.shape[-1] == 1 else a
        return out

    def frame_info(self, f: int) -> dict:
        """The frame's ``frame.json`` (time_s, performer_maps_frame, renderer, static, files)."""
        p = self.frame_dir(f) / "frame.json"
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"{p}: missing or unreadable ({exc})") from None

    def performer(self):
        """The :class:`diffcap.performer.run.PerformerRun` that ``performer.json`` names."""
        from ..performer.run import PerformerRun

        p = self.root / "performer.json"
        try:
            info = json.loads(p.read_text())
            return PerformerRun.open(info["performer_dir"])
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"{p}: missing or unreadable ({exc}); this capture has no performer run behind it") from None

    def mesh(self, f: int, run=None):
        """The performer's world mesh at frame f's machine-vision slot (the geometry recovery estimates)."""
        return (run or self.performer()).mesh_at(self.frame_time(f))

    def maps(self, f: int, run=None):
        """The performer's PBR maps rendered in frame f (``frame.json: performer_maps_frame``)."""
        return (run or self.performer()).maps(int(self.frame_info(f).get("performer_maps_frame", 0)))


class TruthGeometry:
    """``recover photometric --geometry truth``: frame -> the performer's mesh (see module docstring)."""

    label = TRUTH_GEOMETRY_NOTE

    def __init__(self, capture_dir):
        self.truth = CaptureTruth(capture_dir)
        self.run = self.truth.performer()

    def __call__(self, f: int):
        return self.truth.mesh(f, self.run)
