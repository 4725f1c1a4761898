"""The illumination schedule: which LEDs are lit, how bright, in each subframe of a 1/24 s frame.

Pattern values for a light unit at unit direction w (Ma et al. 2007):

    full  1            gx (1 + w_x)/2    gxc (1 - w_x)/2     (same for y, z)
    olat:<u>  1 on unit u only            off  0

so gradient + complement = full for every LED. A subframe lights one polarization group (or
both) with its pattern; every LED's drive is in [0, 1] times ``lights.led_intensity``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import ConfigError
from .config import SubframeSpec

_AXES = {"x": 0, "y": 1, "z": 2}


def pattern_values(pattern: str, unit_dir: np.ndarray) -> np.ndarray:
    """Per-unit drive in [0, 1], float64 (U,), for a pattern name and unit directions (U, 3)."""
    U = len(unit_dir)
    if pattern == "full":
        return np.ones(U)
    if pattern == "off":
        return np.zeros(U)
    if pattern.startswith("olat:"):
        try:
            u = int(pattern[5:])
        except ValueError:
            raise ConfigError(f"pattern {pattern!r}: expected olat:<unit index>") from None
        if not 0 <= u < U:
            raise ConfigError(f"pattern {pattern!r}: unit index out of range 0..{U - 1}")
        v = np.zeros(U)
        v[u] = 1.0
        return v
    if len(pattern) in (2, 3) and pattern[0] == "g" and pattern[1] in _AXES and pattern[2:] in ("", "c"):
        w = unit_dir[:, _AXES[pattern[1]]]
        return (1.0 - w) / 2.0 if pattern.endswith("c") else (1.0 + w) / 2.0
    raise ConfigError(f"unknown pattern {pattern!r} (full, off, gx/gy/gz, gxc/gyc/gzc, olat:<unit>)")


@dataclass(frozen=True)
class Subframe:
    """One scheduled subframe: its slot index k, exposure start (seconds from the frame start), spec."""

    index: int
    time_offset: float
    spec: SubframeSpec

    @property
    def name(self) -> str:
        """A file-name-safe label, e.g. ``k07_gx_lat``."""
        return f"k{self.index:02d}_{self.spec.pattern.replace(':', '')}_{self.spec.group}"


def subframes(dome) -> list[Subframe]:
    """The dome's schedule with times: slot k starts at k / high_speed_hz after the frame start."""
    T = dome.subframe_period
    return [Subframe(k, k * T, s) for k, s in enumerate(dome.config.schedule)]


def led_intensities(dome, spec: SubframeSpec) -> np.ndarray:
    """Radiant intensity of every LED (W/sr, before its polarizer) for a subframe, float64 (L,)."""
    per_unit = pattern_values(spec.pattern, dome.unit_dir)
    led = per_unit[dome.led_unit] * dome.config.lights.led_intensity
    if spec.group != "both":
        led = np.where(dome.led_group == dome.group_index(spec.group), led, 0.0)
    return led


def validate_schedule(dome) -> None:
    """Check the schedule fits the timing and names known patterns/groups; raise ConfigError if not."""
    cfg = dome.config
    K = len(cfg.schedule)
    if K == 0:
        raise ConfigError("schedule: empty")
    per_frame = cfg.timing.high_speed_hz / cfg.timing.machine_vision_hz
    if abs(per_frame - round(per_frame)) > 1e-9 or K != round(per_frame):
        raise ConfigError(f"schedule: {K} subframes but {cfg.timing.high_speed_hz:g} Hz / "
                          f"{cfg.timing.machine_vision_hz:g} Hz = {per_frame:g} triggers per frame")
    groups = set(cfg.lights.groups) | {"both"}
    for k, s in enumerate(cfg.schedule):
        if s.group not in groups:
            raise ConfigError(f"schedule[{k}]: unknown group {s.group!r} (have {', '.join(sorted(groups))})")
        if s.role not in ("pattern", "tracking"):
            raise ConfigError(f"schedule[{k}]: role must be 'pattern' or 'tracking', got {s.role!r}")
        pattern_values(s.pattern, dome.unit_dir[:1] if len(dome.unit_dir) else np.zeros((1, 3)))
    slot = cfg.timing.machine_vision_slot
    if not 0 <= slot < K or cfg.schedule[slot].pattern != "full" or cfg.schedule[slot].group != "both":
        raise ConfigError(f"timing.machine_vision_slot = {slot} must be a full-on 'both' subframe")


def find(dome, pattern: str, group: str) -> list[Subframe]:
    """All subframes showing ``pattern`` through ``group`` (the default schedule has two of each)."""
    return [s for s in subframes(dome) if s.spec.pattern == pattern and s.spec.group == group]
