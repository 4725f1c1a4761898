"""Effects the fast renderer leaves out, measured with the reference renderer: inter-reflection per facial region.

The fast renderer is direct light only. The reference renderer (diffcap.capture.reference:
polarizer sheets, stokes + volpath) adds inter-reflections with ``max_depth > 2`` (light from
the nose onto the cheeks, inside the eye sockets, between the lips). This module renders the
same lighting condition at ``max_depth = 2`` and at a deeper ``max_depth`` and reports, per
facial region (diffcap.performer.regions, from the performer's landmarks), the extra radiance
``(I_deep - I_direct) / I_direct`` on skin pixels. Reads the performer run (ground truth): this is
validation, not recovery.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RegionEffect:
    """Inter-reflection in one region: ``extra`` = sum(I_deep - I_direct) / sum(I_direct); ``pixels`` counted."""

    region: str
    extra: float
    pixels: int


def interreflection_by_region(dome, camera, content, positions_of_landmarks: np.ndarray, spec, *, spp: int = 16,
                              depth: int = 4, seed: int = 0, min_weight: float = 0.5,
                              regions=("nose", "cheeks", "under_eyes", "lips", "forehead", "chin")) -> list[RegionEffect]:
    """Extra radiance from inter-reflection per region, one camera and lighting condition (S0, no analyzer).

    Args:
        content: the performer's :class:`~diffcap.capture.content.SceneContent` at one time.
        positions_of_landmarks: float (68, 3) the 68 landmarks on that mesh, metres.
        spec: the lighting condition (e.g. ``SubframeSpec("full", "lat")``).
        depth: the deeper volpath depth (2 = direct only).
        min_weight: a pixel belongs to a region where its region weight exceeds this.

    Returns:
        One :class:`RegionEffect` per region, plus ``"skin"`` (all skin pixels). Switches Mitsuba's
        variant (mono polarized for the reference, rgb for the truth buffers).
    """
    from ..capture.fast import render_gt
    from ..capture.reference import render_reference
    from ..core import mitsuba_env
    from ..performer.regions import region_weights

    mitsuba_env.init("rgb")
    gt = render_gt(dome, camera, content, spp=1, specs=[])
    mitsuba_env.init("mono_polarized")
    kw = dict(spp=spp, seed=seed, analyzer_deg=None)
    I2 = render_reference(dome, camera, content, spec, max_depth=2, **kw)["image"][..., 0].astype(np.float64)
    Id = render_reference(dome, camera, content, spec, max_depth=depth, **kw)["image"][..., 0].astype(np.float64)
    skin = (gt["part"] == 1) & (gt["alpha"] > 0.99) & (I2 > 0)
    w = region_weights(gt["position"][skin].reshape(-1, 3), np.asarray(positions_of_landmarks, np.float64),
                       names=tuple(regions))
    out = []
    for name in regions:
        sel = np.zeros_like(skin)
        sel[skin] = w[name] > min_weight
        out.append(RegionEffect(name, float((Id[sel] - I2[sel]).sum() / max(I2[sel].sum(), 1e-30)), int(sel.sum())))
    out.append(RegionEffect("skin", float((Id[skin] - I2[skin]).sum() / max(I2[skin].sum(), 1e-30)), int(skin.sum())))
    return out
