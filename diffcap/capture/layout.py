"""Reading a capture folder: what a real light stage records (docs/CAPTURE_LAYOUT.md).

:class:`CaptureFolder` gives recovery exactly what a physical FaStage session has:

- ``calibration.yml``  the cameras (OpenCV calibration; :func:`diffcap.stage.cameras.read_calibration`);
- ``schedule.json``    the subframe schedule, checked against ``dome.toml``'s;
- ``dome.toml``        the dome (LED positions, polarizers, timing);
- ``frames/fNNNN/hs/<camera>/kKK_<pattern>_<group>.exr`` and ``frames/fNNNN/mv/<camera>.exr``,
  layer ``rgb`` only (what the sensors recorded; a synthetic capture writes nothing else into them).

Nothing else is opened: not ``performer.json``, not the ``radiance``/``diffuse``/``specular``
layers (``frames/fNNNN/truth/``), not ``gt/`` nor ``frame.json``. ``manifest.json`` is optional (a user's own capture need not
have one); without it the frames are the ``frames/fNNNN`` folders present. The rendered truth
beside a synthetic capture is read by :mod:`diffcap.capture.truth`, which only validation and
evaluation code imports. The writer and checker of the layout are :mod:`diffcap.capture.dataset`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..core import exr
from ..core.errors import InputError
from ..core.frames import frame_dir, list_frames
from ..stage.cameras import read_calibration
from ..stage.schedule import subframes

RECORDED = "rgb"
"""The one image layer a real camera records (noisy, quantized, radiance units)."""
TRUTH_LAYERS = ("radiance", "diffuse", "specular")
"""Image layers a renderer adds beside ``rgb``; only :class:`diffcap.capture.truth.CaptureTruth` reads them."""


def subframe_rel(camera: str, name: str) -> str:
    """``hs/<camera>/<subframe name>.exr`` inside a frame folder."""
    return f"hs/{camera}/{name}.exr"


def mv_rel(camera: str) -> str:
    """``mv/<camera>.exr`` inside a frame folder."""
    return f"mv/{camera}.exr"


def truth_rel(rel: str) -> str:
    """``truth/<rel>``: the rendered truth layers of the recorded image ``rel`` (``hs/...`` or
    ``mv/...``) inside a frame folder, in a file of their own, so that recovery's reads decode the
    recorded pixels only."""
    return f"truth/{rel}"


class CaptureFolder:
    """Read access to the recorded part of a capture folder (layout in the module docstring).

    Attributes:
        root: the folder. dome: :class:`diffcap.stage.dome.Dome` of ``dome.toml``.
        cameras: name -> calibrated camera; hs / mv: the high-speed / machine-vision cameras.
        frames: the capture's frame numbers (``manifest.json`` ``frames``, else the frame folders).
    """

    layers = (RECORDED,)
    """image layers this reader may open"""

    def __init__(self, root: str | os.PathLike):
        from ..core.config import from_dict, load_toml
        from ..stage.config import DomeConfig
        from ..stage.dome import Dome
        from ..stage.schedule import validate_schedule

        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: capture folder not found")
        self.dome = Dome(from_dict(DomeConfig, load_toml(self.root / "dome.toml"), where=str(self.root / "dome.toml")))
        validate_schedule(self.dome)
        self.cameras = {c.name: c for c in read_calibration(self.root / "calibration.yml")}
        self.hs = [c for c in self.cameras.values() if c.kind == "high_speed"]
        self.mv = [c for c in self.cameras.values() if c.kind == "machine_vision"]
        self.frames = self._frames()
        self._check_schedule()

    def _frames(self) -> list[int]:
        p = self.root / "manifest.json"
        if p.is_file():
            try:
                return [int(f) for f in json.loads(p.read_text()).get("frames", [])]
            except (OSError, ValueError, TypeError) as exc:
                raise InputError(f"{p}: unreadable ({exc})") from None
        return list_frames(self.root)

    def _check_schedule(self):
        p = self.root / "schedule.json"
        try:
            sched = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"{p}: missing or unreadable ({exc})") from None
        mine = subframes(self.dome)
        if len(sched) != len(mine) or any(s["name"] != m.name for s, m in zip(sched, mine)):
            raise InputError(f"{p}: schedule does not match dome.toml's ({len(sched)} vs {len(mine)} subframes)")

    def require_hs(self) -> None:
        """Raise InputError unless calibration.yml has high-speed cameras (photometric recovery needs them)."""
        if not self.hs:
            raise InputError(f"{self.root / 'calibration.yml'}: no high-speed cameras")

    def frame_dir(self, f: int) -> Path:
        """``ROOT/frames/fNNNN``."""
        return frame_dir(self.root, f)

    def frame_time(self, f: int) -> float:
        """Time of frame f's machine-vision slot (when its geometry is captured), seconds."""
        slot = self.dome.config.timing.machine_vision_slot
        return f * self.dome.frame_period + subframes(self.dome)[slot].time_offset

    def _layer(self, layer: str) -> str:
        if layer not in self.layers:
            raise InputError(f"{self.root}: layer {layer!r} is rendered truth, not a recording; recovery reads "
                             f"only {RECORDED!r} (validation opens the capture with diffcap.capture.truth)")
        return layer

    def _image_path(self, f: int, rel: str, layer: str) -> Path:
        """The file that holds ``layer`` of image ``rel`` in frame f: the recorded file for ``rgb``,
        ``truth/<rel>`` for a truth layer. A frame without a ``truth/`` folder (a capture of format
        ``diffcap.capture/1``) kept every layer in the recorded file: read there."""
        d = self.frame_dir(f)
        if layer != RECORDED and (d / "truth").is_dir():
            return d / truth_rel(rel)
        return d / rel

    def subframe(self, f: int, camera, k: int, layer: str = RECORDED) -> np.ndarray:
        """Subframe k of one high-speed camera, float32 (H, W, 3); missing/bad files raise InputError."""
        s = subframes(self.dome)[k]
        layer = self._layer(layer)
        p = self._image_path(f, subframe_rel(camera.name, s.name), layer)
        if not p.is_file():
            raise InputError(f"{p}: missing subframe {s.index} ({s.spec.pattern}, {s.spec.group}) of camera {camera.name}")
        return exr.read_layers(p, {layer: "RGB"}, shape=(camera.height, camera.width))[layer]

    def mv_image(self, f: int, camera, layer: str = RECORDED) -> np.ndarray:
        """Frame f's machine-vision image of ``camera``, float32 (H, W, 3)."""
        layer = self._layer(layer)
        p = self._image_path(f, mv_rel(camera.name), layer)
        if not p.is_file():
            raise InputError(f"{p}: missing machine-vision image of camera {camera.name}, frame {f}")
        return exr.read_layers(p, {layer: "RGB"}, shape=(camera.height, camera.width))[layer]
