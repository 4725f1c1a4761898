"""The FaStage dome: light units, their LEDs and polarizers, and the cameras, as arrays.

Frames and angle conventions are in docs/NOTATION.md. The dome's pole is world +y; a unit at
unit direction ``w`` (from the head centre) has the tangent frame

    e_phi   = normalize(y x w)      (along the line of latitude, horizontal)
    e_theta = w x e_phi             (along the line of longitude, toward the pole)

Group ``lat`` LEDs carry polarizers transmitting along ``e_phi``, group ``lon`` along ``e_theta``
(Ghosh et al. 2011's latitude-longitude arrangement): the two are orthogonal and tangent to the
dome. With a vertical analyzer on a camera near the equator, ``lat`` light reflected specularly
toward the camera is cross-polarized and ``lon`` light parallel-polarized.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..core.config import from_dict, load_preset
from .cameras import Camera, make_rig
from .config import DomeConfig


def fibonacci_hemisphere(n: int) -> np.ndarray:
    """``n`` unit directions spread evenly over the hemisphere z >= 0, float64 (n, 3).

    Equal-area Fibonacci lattice: z_i = 1 - (i + 0.5)/n (uniform in z is uniform in area),
    azimuth i * golden angle.
    """
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (i + 0.5) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def tangent_frame(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude/longitude tangents (e_phi, e_theta), each float64 (..., 3), for unit directions w.

    At the poles (w parallel to y) e_phi falls back to world +x.
    """
    y = np.array([0.0, 1.0, 0.0])
    e_phi = np.cross(y, w)
    ln = np.linalg.norm(e_phi, axis=-1, keepdims=True)
    e_phi = np.where(ln > 1e-9, e_phi / np.maximum(ln, 1e-12), np.array([1.0, 0.0, 0.0]))
    e_theta = np.cross(w, e_phi)
    return e_phi, e_theta


@dataclass(frozen=True)
class Dome:
    """A dome preset turned into geometry. Array fields (L = units x leds_per_unit LEDs):

    unit_dir: float64 (U, 3) unit directions of the light units from the head centre.
    unit_pos: float64 (U, 3) positions, metres.
    led_pos: float64 (L, 3) LED positions, metres; LED l belongs to unit l // leds_per_unit.
    led_normal: float64 (L, 3) emitting direction (toward the head centre).
    led_group: int (L,) polarization group index (0 = ``groups[0]``, 1 = ``groups[1]``).
    led_pol_axis: float64 (L, 3) unit transmission axis of each LED's polarizer, tangent to the dome.
    """

    config: DomeConfig

    @cached_property
    def unit_dir(self) -> np.ndarray:
        lc = self.config.lights
        # Oversample the lattice when an elevation cut removes units, so exactly `units` remain.
        n = lc.units
        for _ in range(64):
            d = fibonacci_hemisphere(n)
            elev = np.degrees(np.arcsin(np.clip(d[:, 1], -1, 1)))
            d = d[elev >= lc.min_elevation_deg]
            if len(d) >= lc.units:
                break
            n = int(math.ceil(n * lc.units / max(len(d), 1))) + 1
        return d[: lc.units]

    @property
    def n_units(self) -> int:
        return self.config.lights.units

    @property
    def n_leds(self) -> int:
        return self.n_units * self.config.lights.leds_per_unit

    @cached_property
    def unit_pos(self) -> np.ndarray:
        return self.unit_dir * self.config.lights.radius

    @cached_property
    def _leds(self):
        lc = self.config.lights
        w = self.unit_dir
        e_phi, e_theta = tangent_frame(w)
        k = np.arange(lc.leds_per_unit)
        ang = 2 * math.pi * k / lc.leds_per_unit
        off = (np.cos(ang)[None, :, None] * e_phi[:, None, :] + np.sin(ang)[None, :, None] * e_theta[:, None, :])
        pos = self.unit_pos[:, None, :] + lc.led_ring_radius * off
        group = np.broadcast_to(k % 2, (len(w), lc.leds_per_unit))
        axis = np.where(group[..., None] == 0, e_phi[:, None, :], e_theta[:, None, :])
        normal = np.broadcast_to(-w[:, None, :], pos.shape)
        return (pos.reshape(-1, 3), np.ascontiguousarray(normal.reshape(-1, 3)), group.reshape(-1).astype(np.int64),
                np.ascontiguousarray(axis.reshape(-1, 3)))

    @property
    def led_pos(self) -> np.ndarray:
        return self._leds[0]

    @property
    def led_normal(self) -> np.ndarray:
        return self._leds[1]

    @property
    def led_group(self) -> np.ndarray:
        return self._leds[2]

    @property
    def led_pol_axis(self) -> np.ndarray:
        return self._leds[3]

    @property
    def led_unit(self) -> np.ndarray:
        """int (L,) the unit each LED belongs to."""
        return np.repeat(np.arange(self.n_units), self.config.lights.leds_per_unit)

    def group_index(self, name: str) -> int:
        """Index of a polarization group by name."""
        groups = self.config.lights.groups
        if name not in groups:
            raise ValueError(f"unknown polarization group {name!r} (have {groups})")
        return groups.index(name)

    @cached_property
    def cameras(self) -> tuple[Camera, ...]:
        """Every camera of the stage, machine-vision first (names ``mv00``.., ``hs00``..)."""
        cams: list[Camera] = []
        for rig in self.config.cameras:
            cams.extend(make_rig(rig))
        return tuple(cams)

    def cameras_of(self, kind: str) -> tuple[Camera, ...]:
        """Cameras of one kind (``machine_vision`` or ``high_speed``)."""
        return tuple(c for c in self.cameras if c.kind == kind)

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} (have {', '.join(c.name for c in self.cameras)})")

    @property
    def subframes_per_frame(self) -> int:
        return len(self.config.schedule)

    @property
    def subframe_period(self) -> float:
        """Seconds between high-speed triggers (1/912 s by default)."""
        return 1.0 / self.config.timing.high_speed_hz

    @property
    def frame_period(self) -> float:
        """Seconds between machine-vision triggers (1/24 s)."""
        return 1.0 / self.config.timing.machine_vision_hz


def load_dome(preset: str | Path = "fastage", overrides: dict | None = None) -> Dome:
    """Load a dome preset (name in ``scenes/`` or a path) and validate it."""
    from ..core.config import deep_merge
    from .schedule import validate_schedule

    data = load_preset(preset, "scenes")
    if overrides:
        data = deep_merge(data, overrides)
    cfg = from_dict(DomeConfig, data, where=f"scenes/{Path(str(preset)).stem}")
    dome = Dome(cfg)
    validate_schedule(dome)
    return dome
