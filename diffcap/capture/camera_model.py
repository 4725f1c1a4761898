"""What a camera sensor makes of the rendered radiance: exposure, shot/read noise, quantization.

Model (per pixel and channel, seeded): the radiance L (W/(sr m^2)) becomes
``e = L / saturation_radiance * full_well_e`` electrons (``saturation_radiance`` is the radiance
that fills the well during the camera's exposure), shot noise ``Poisson(e)``, read noise
``N(0, read_noise_e^2)``, then the ADC maps ``[0, full_well_e]`` to ``[0, 2^bit_depth - 1]``
(rounding, clipping). The recorded value is written back in radiance units,
``DN / (2^bit_depth - 1) * saturation_radiance``, so an ideal sensor records L itself (until
saturation) and users never need the gain; the gain is in the file's metadata.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorConfig:
    """Sensor simulation switches (numbers per camera come from the dome's camera rigs)."""

    saturation_radiance: float = 4.0
    """radiance, W/(sr m^2), that fills the full well in one exposure (sets the exposure)"""
    noise: bool = True
    """add Poisson shot noise and Gaussian read noise"""
    quantize: bool = True
    """round to the camera's bit depth (and clip at saturation)"""

    def __post_init__(self):
        if not self.saturation_radiance > 0:
            raise ValueError("saturation_radiance must be > 0")


def record(radiance: np.ndarray, camera, sensor: SensorConfig, seed_key) -> np.ndarray:
    """The image a camera records, float32 like ``radiance`` (H, W, C), in radiance units.

    Args:
        radiance: float32 (H, W, C) noise-free linear radiance.
        camera: a :class:`~diffcap.stage.cameras.Camera` (``full_well_e``, ``read_noise_e``,
            ``bit_depth``).
        sensor: the switches and exposure.
        seed_key: a sequence of ints (e.g. ``(seed, frame, camera index, subframe)``); the
            noise depends only on it, so any order of rendering gives the same files.
    """
    L = np.asarray(radiance, np.float64)
    if not np.isfinite(L).all():
        raise ValueError("record(): radiance holds NaN/Inf")
    fw = float(camera.full_well_e)
    e = np.maximum(L, 0.0) / sensor.saturation_radiance * fw
    if sensor.noise:
        rng = np.random.default_rng(np.random.SeedSequence([int(k) for k in seed_key]))
        e = rng.poisson(e).astype(np.float64) + rng.normal(0.0, float(camera.read_noise_e), size=e.shape)
    levels = float(2 ** int(camera.bit_depth) - 1)
    if sensor.quantize:
        dn = np.clip(np.round(e / fw * levels), 0.0, levels)
        out = dn / levels * sensor.saturation_radiance
    else:
        out = e / fw * sensor.saturation_radiance
    return out.astype(np.float32)


def noise_sigma(radiance: np.ndarray, camera, sensor: SensorConfig) -> np.ndarray:
    """Predicted standard deviation of :func:`record` (radiance units; quantization excluded)."""
    fw = float(camera.full_well_e)
    e = np.maximum(np.asarray(radiance, np.float64), 0) / sensor.saturation_radiance * fw
    return np.sqrt(e + float(camera.read_noise_e) ** 2) / fw * sensor.saturation_radiance


def metadata(camera, sensor: SensorConfig) -> dict:
    """The sensor numbers stored in each recorded EXR's header."""
    return {"camera": camera.name, "bit_depth": int(camera.bit_depth), "full_well_e": float(camera.full_well_e),
            "read_noise_e": float(camera.read_noise_e), "saturation_radiance": sensor.saturation_radiance,
            "noise": sensor.noise, "quantize": sensor.quantize, "units": "W/(sr m^2) (linear radiance)"}
