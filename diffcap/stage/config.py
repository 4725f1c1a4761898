"""Config dataclasses of a dome preset (``scenes/*.toml``). Units: metres, degrees, hertz."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class LightsConfig:
    """The LED dome."""

    units: int = 146
    """number of light units, spread evenly (Fibonacci lattice) over the front hemisphere"""
    radius: float = 1.6
    """dome radius, metres (distance from the head centre to each unit)"""
    min_elevation_deg: float = -90.0
    """units whose elevation (angle above the horizontal plane) is below this are not used; -90 keeps the whole front hemisphere"""
    leds_per_unit: int = 6
    """LEDs per unit, on a ring, alternating between the two polarization groups"""
    led_ring_radius: float = 0.04
    """radius of the ring of LEDs inside a unit, metres"""
    led_radius: float = 0.008
    """radius of one LED's emitting disk, metres (the emitter size in scenes)"""
    led_intensity: float = 1.0
    """radiant intensity of one LED at full drive, W/sr, before its polarizer"""
    groups: tuple[str, str] = ("lat", "lon")
    """polarization group names: 'lat' polarizers along lines of latitude, 'lon' along longitude"""
    cross_group: str = "lat"
    """the group that is cross-polarized for cameras with a vertical analyzer (near the equator)"""


@dataclass(frozen=True)
class CameraRigConfig:
    """One kind of camera (all cameras of the kind share sensor and lens)."""

    kind: str
    """'machine_vision' or 'high_speed'"""
    width: int
    """sensor width, pixels"""
    height: int
    """sensor height, pixels"""
    fps: float
    """frame rate, Hz"""
    bit_depth: int
    """ADC bit depth (quantization of the recorded images)"""
    pixel_pitch_um: float
    """pixel pitch, micrometres"""
    focal_mm: float
    """lens focal length, millimetres"""
    distance: float
    """distance from the camera centre to the head centre, metres"""
    yaw_deg: tuple[float, ...]
    """camera azimuths around +y (0 = frontal on +z, positive toward the performer's left, +x)"""
    elevation_deg: tuple[float, ...] = (0.0,)
    """camera elevations; cameras = every (elevation, yaw) pair, elevation-major"""
    polarizer_deg: float | None = None
    """linear analyzer angle in the image plane (docs/NOTATION.md), None for no polarizer"""
    exposure_s: float = 0.001
    """exposure time, seconds"""
    full_well_e: float = 20000.0
    """full-well capacity, electrons (shot noise)"""
    read_noise_e: float = 5.0
    """read noise, electrons RMS"""


@dataclass(frozen=True)
class SubframeSpec:
    """One subframe of the schedule."""

    pattern: str
    """'full', 'gx','gy','gz' (gradient (1+w)/2), 'gxc','gyc','gzc' (complement (1-w)/2), 'olat:<unit>', 'off'"""
    group: str
    """polarization group lit: a group name, or 'both'"""
    role: str = "pattern"
    """'pattern' (photometric) or 'tracking' (full-on, for motion compensation)"""


@dataclass(frozen=True)
class TimingConfig:
    """Trigger signals from one generator, phase-locked."""

    high_speed_hz: float = 912.0
    """trigger of the high-speed cameras and the LEDs"""
    machine_vision_hz: float = 24.0
    """trigger of the machine-vision cameras (one capture frame)"""
    machine_vision_slot: int = 0
    """subframe slot during which the machine-vision cameras expose (must be a full-on 'both' slot)"""


@dataclass(frozen=True)
class DomeConfig:
    """A whole stage preset."""

    name: str = "fastage"
    """preset name"""
    lights: LightsConfig = field(default_factory=LightsConfig)
    """the LED dome"""
    cameras: tuple[CameraRigConfig, ...] = ()
    """camera kinds"""
    timing: TimingConfig = field(default_factory=TimingConfig)
    """trigger timing"""
    schedule: tuple[SubframeSpec, ...] = ()
    """subframes of one 1/24 s interval, in order"""
