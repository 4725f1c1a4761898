"""Config of a rendered capture (``synth/capture_*.toml``), filled by ``core.config.from_dict``."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from .camera_model import SensorConfig
from .subsurface import SubsurfaceConfig


@dataclass(frozen=True)
class ViewsConfig:
    """Which cameras are rendered, and how small."""

    machine_vision: tuple[str, ...] | None = None
    """machine-vision camera names (None: every one of the dome)"""
    high_speed: tuple[str, ...] | None = None
    """high-speed camera names (None: every one of the dome)"""
    machine_vision_scale: float = 1.0
    """image scale of the machine-vision cameras (1 = full sensor resolution)"""
    high_speed_scale: float = 1.0
    """image scale of the high-speed cameras"""

    def __post_init__(self):
        if not (0 < self.machine_vision_scale <= 1 and 0 < self.high_speed_scale <= 1):
            raise ValueError("views.*_scale must be in (0, 1]")


@dataclass(frozen=True)
class CaptureConfig:
    """A rendered capture."""

    description: str = ""
    """one line: what this preset is for"""
    dome: str = "fastage"
    """dome preset (scenes/)"""
    renderer: Literal["fast", "reference"] = "fast"
    """'fast' (analytic, one pass per view and time) or 'reference' (polarizer sheets, stokes+volpath)"""
    spp: int = 4
    """pixel samples of the fast renderer (box filter)"""
    led_sampling: Literal["all", "unit", "interleaved"] = "all"
    """LED term of the fast renderer: 'all' evaluates every lit LED at every pixel sample (the original
    path); 'unit' evaluates one LED per unit and polarization group per sample, stratified over the
    pixel's samples, on the samples that hit a surface only; 'interleaved' as 'unit', and a pixel's
    samples fall in ``led_split`` classes that share the clusters (each class takes every led_split-th
    one, weighted led_split), so a pass runs about 1/led_split of the LED loop (diffcap.capture.fast.FastRenderer;
    benchmarks/bench_capture.py --frame compares the two on whole frames)"""
    led_split: int = 2
    """'interleaved' only: the number of sample classes that share a pixel's LED clusters (it must divide spp)"""
    visibility: Literal["rays", "time", "frame"] = "rays"
    """LED shadows of the fast renderer: 'rays' casts a shadow ray per pixel sample and LED (or cluster);
    'time' caches every LED cluster's visibility from every mesh vertex once per subframe time and
    reads it at each sample (barycentric weights on the hit triangle); 'frame' caches it once per
    frame, at the frame's middle subframe, for all its subframes (diffcap/capture/visibility.py;
    errors in docs/CAPTURE_SPEED.md)"""
    reference_spp: int = 256
    """samples per pixel of the reference renderer"""
    reference_max_depth: int = 2
    """volpath depth of the reference renderer (2 = direct light only, as the fast renderer)"""
    static: bool = False
    """render every subframe at its frame's start time (no motion within a frame)"""
    frames: int = 2
    """frames rendered when --frames is not given (from frame 0)"""
    seed: int = 0
    """seed of pixel jitter and sensor noise"""
    components: bool = True
    """store the pure-diffuse and pure-specular radiance of each image (ground truth for separation)"""
    previews: bool = True
    """write PNG previews per frame"""
    recorded_compression: Literal["zip", "rle", "none"] = "zip"
    """lossless EXR compression of the recorded images (``mv/``, ``hs/``: the ``rgb`` layer alone,
    the files recovery reads). 'zip' is the smallest; 'none' costs the least CPU to read (a third
    of ZIP's on a 4K subframe) and 'rle' more than ZIP on noisy images (docs/SCALE.md). The rendered
    truth beside them (``truth/``) is always ZIP."""
    views: ViewsConfig = field(default_factory=ViewsConfig)
    """cameras and their sizes"""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """exposure, noise and quantization"""
    subsurface: SubsurfaceConfig = field(default_factory=SubsurfaceConfig)
    """skin subsurface scattering (``[subsurface] enabled = true``): the fast renderer's screen-space
    diffusion of the skin's irradiance (diffcap.capture.subsurface)"""

    def __post_init__(self):
        if self.renderer not in ("fast", "reference"):
            raise ValueError(f"renderer must be 'fast' or 'reference', got {self.renderer!r}")
        if self.led_sampling not in ("all", "unit", "interleaved"):
            raise ValueError(f"led_sampling must be 'all', 'unit' or 'interleaved', got {self.led_sampling!r}")
        if self.visibility not in ("rays", "time", "frame"):
            raise ValueError(f"visibility must be 'rays', 'time' or 'frame', got {self.visibility!r}")
        if self.led_sampling == "interleaved" and (self.led_split < 1 or self.spp % self.led_split):
            raise ValueError(f"led_split must divide spp (spp {self.spp}, led_split {self.led_split})")
        if self.spp < 1 or self.reference_spp < 1 or self.frames < 1 or self.reference_max_depth < 2:
            raise ValueError("spp, reference_spp, frames must be >= 1 and reference_max_depth >= 2")
