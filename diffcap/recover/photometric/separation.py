"""Diffuse/specular separation from the cross- and parallel-polarized images of one pattern.

Model (docs/MITSUBA_FINDINGS.md, polarized rendering; measured with polarizer sheets and a virtual analyzer): the diffuse light
leaving skin is depolarized, so an ideal linear analyzer passes ``t_depol`` = 1/2 of it in
either orientation; the single-scattered specular light keeps the LED's polarization, so the
analyzer passes ``t_spec_parallel`` (~1) of it in the parallel image and ``t_spec_cross`` (~0)
in the cross image::

    cross    = t_depol * D + t_spec_cross    * S
    parallel = t_depol * D + t_spec_parallel * S

``D`` is the diffuse radiance the group's LEDs would produce seen *without* an analyzer, ``S``
the specular radiance (same units as the images). Solving the 2x2 system per pixel gives both.
The weak polarization of the diffuse light (Fresnel transmission out of the surface) makes
``parallel - cross`` over-estimate S by a few percent at grazing light (the table in docs/MITSUBA_FINDINGS.md);
:mod:`diffcap.validation.validate` measures that leakage against pure-diffuse/specular renders.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SeparationConfig:
    """Analyzer transmissions of the polarization model above."""

    t_depol: float = 0.5
    """fraction of depolarized (diffuse) light an analyzer passes; 0.5 for an ideal linear polarizer"""
    t_spec_parallel: float = 1.0
    """fraction of the polarization-preserving specular light passed in the parallel-polarized image"""
    t_spec_cross: float = 0.0
    """fraction of the specular light leaking into the cross-polarized image"""

    def __post_init__(self):
        if not 0 < self.t_depol <= 1:
            raise ValueError(f"t_depol must be in (0, 1], got {self.t_depol}")
        if self.t_spec_parallel - self.t_spec_cross <= 1e-6:
            raise ValueError("t_spec_parallel must exceed t_spec_cross")


def separate(cross: np.ndarray, parallel: np.ndarray, cfg: SeparationConfig = SeparationConfig()
             ) -> tuple[np.ndarray, np.ndarray]:
    """Split one pattern's polarized pair into (diffuse, specular) radiance.

    Args:
        cross: float32 (..., 3) linear image through the cross-polarized group.
        parallel: float32 (..., 3) the same pattern through the parallel-polarized group.

    Returns:
        (D, S): float32 (..., 3) each. D: diffuse radiance without analyzer; S: specular radiance
        (may be slightly negative in noise; callers clamp where they need to).
    """
    cross = np.asarray(cross, np.float32)
    parallel = np.asarray(parallel, np.float32)
    if cross.shape != parallel.shape:
        raise ValueError(f"cross {cross.shape} and parallel {parallel.shape} images differ in shape")
    S = (parallel - cross) * np.float32(1.0 / (cfg.t_spec_parallel - cfg.t_spec_cross))
    if cfg.t_spec_cross:
        D = (cross - np.float32(cfg.t_spec_cross) * S) * np.float32(1.0 / cfg.t_depol)
    else:
        D = cross * np.float32(1.0 / cfg.t_depol)
    return D, S


def leakage(cross: np.ndarray, pure_specular: np.ndarray, pure_diffuse: np.ndarray, mask: np.ndarray,
            est_specular: np.ndarray, cfg: SeparationConfig = SeparationConfig()) -> dict[str, float]:
    """Separation errors against ground-truth renders (all float (H, W, 3), mask (H, W)).

    Returns:
        ``specular_leakage``: energy of the cross image not explained by ``t_depol * pure_diffuse``,
        relative to the pure specular energy (0 for an ideal analyzer);
        ``diffuse_contamination``: energy of ``est_specular - pure_specular`` relative to the pure
        specular energy (the diffuse light that ``parallel - cross`` lets through).
    """
    m = np.asarray(mask) > 0.5
    spec_e = float(np.abs(pure_specular[m]).sum()) + 1e-30
    leak = float(np.abs(cross[m] - cfg.t_depol * pure_diffuse[m]).sum()) / spec_e
    contam = float(np.abs(est_specular[m] - pure_specular[m]).sum()) / spec_e
    return {"specular_leakage": leak, "diffuse_contamination": contam}
