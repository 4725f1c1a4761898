"""Relit comparisons: the truth and every method's asset frame rendered by the same renderer.

Both sides go through :func:`diffcap.asset.renderer.asset_content` (geometry map -> template mesh,
posed by the frame's head pose, PBR stack as the capture's skin material) and
:func:`diffcap.asset.renderer.render` with the same camera, lighting, samples and seed, so any
difference between the images is the asset's. The truth is the held-out frame's ground-truth
geometry map and full-resolution maps (evaluation reads the truth; no training step does).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..asset import renderer as R
from ..core.structures import PBRMaps


@dataclass(frozen=True)
class AssetFrame:
    """One frame of an asset as the renderer takes it.

    Fields: geometry float32 (G, G, 3) head-frame metres; maps :class:`PBRMaps` (any size)."""

    geometry: np.ndarray
    maps: PBRMaps


def maps_from_stack(stack: np.ndarray, roughness: np.ndarray) -> PBRMaps:
    """A (H, W, 7) stack (albedo 3, normal 3, specular 1) + roughness (H', W') -> PBRMaps at (H, W)
    (albedo clipped to [0, 1], specular to >= 0, normals renormalised, roughness resized)."""
    import cv2

    H, W = stack.shape[:2]
    rough = roughness if roughness.shape == (H, W) else cv2.resize(np.asarray(roughness, np.float32), (W, H),
                                                                   interpolation=cv2.INTER_LINEAR)
    n = stack[..., 3:6] / np.maximum(np.linalg.norm(stack[..., 3:6], axis=-1, keepdims=True), 1e-8)
    return PBRMaps(np.clip(stack[..., :3], 0, 1).astype(np.float32), np.maximum(stack[..., 6], 0).astype(np.float32),
                   np.maximum(rough, 1e-3).astype(np.float32), n.astype(np.float32))


def render_frames(template: R.Template, pose, frames: dict[str, AssetFrame], cameras: dict, lights, *, dome=None,
                  spp: int = 32, seed: int = 0, reseed=()) -> dict[tuple[str, str], dict[str, R.Render]]:
    """Render every frame (``"truth"`` and each method) for every (light label, view name).

    One scene per lighting (:class:`~diffcap.asset.renderer.SceneRenderer`), updated in place for
    each frame and crop camera: the frames' maps must share one size, the cameras one image size.
    Returns ``{(light, view): {frame name: Render}}``; all renders of one (light, view) share the seed,
    except the frames named in ``reseed`` (another seed: the Monte Carlo noise floor).
    """
    contents = {n: R.asset_content(template, f.geometry, f.maps, pose) for n, f in frames.items()}
    shapes = {f.maps.albedo.shape for f in frames.values()}
    if len(shapes) != 1:
        raise ValueError(f"render_frames: maps of different sizes {sorted(shapes)}")
    out = {}
    first = next(iter(contents.values()))
    cams = list(cameras.items())
    for light in lights:
        sr = R.SceneRenderer(first, cams[0][1], light, dome=dome, spp=spp)
        for n, c in contents.items():
            sr.set_content(c)
            for vname, cam in cams:
                sr.set_camera(cam)
                out.setdefault((light.label, vname), {})[n] = sr.render(seed + 104729 if n in reseed else seed)
    return out
