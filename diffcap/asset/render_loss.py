"""Stage-3 differentiable-render loss: the whole decoded stack rendered against the crops.

The decoded geometry map (normalised head frame) is mapped back to metres, sampled at the
template mesh's vertex UVs (bilinear, differentiable), posed with the frame's head pose and
rendered with :class:`~diffcap.asset.render_bridge.PBRRenderer` (the scene of the evaluation's
asset renderer, :func:`diffcap.asset.renderer.scene_dict`) under the crop's camera and the lights
that lit the crops, as the training set stores them (``TrainingSet.lights()``: the dome pattern of
the machine-vision images for recovered sets, the crop renderer's point lights for ground-truth
sets; ``dome.toml`` for dome lights). A set without ``lights.json`` is refused (InputError): no
stand-in lights.

Maps fed to the renderer (the decoded stack ``T`` (7, T, T): albedo 3, normal 3, specular 1):
albedo ``T[0:3]`` clamped to [0, 1], tangent-space normal ``T[3:6]`` (renormalised by the
renderer), specular ``T[6]`` clamped at 0, and roughness: the asset decodes none (the paper's
texture stack has no roughness channel), so it is the training set's **neutral roughness map**
resampled to the texture size, fixed (no gradient reaches a network through it).

Loss: the L1 difference of the render and the crop (masked, downsampled to
``RenderLossConfig.size`` by area averaging), averaged over the pixels where both the rendered
skin (its coverage, detached) and the crop's face mask are, times the set's ``image_scale``:
pixels the asset does not model (hair, eyes, the background) do not pull on it.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..core.errors import InputError
from ..core.structures import PBRMaps
from ..stage.cameras import Camera
from .renderer import faces_in_box


def uv_to_grid(uv: np.ndarray, box) -> torch.Tensor:
    """Vertex UVs float (N, 2) (OBJ convention) -> grid_sample coordinates (1, 1, N, 2) over ``box``."""
    u0, v0, u1, v1 = box
    x = 2 * (uv[:, 0] - u0) / (u1 - u0) - 1
    y = 1 - 2 * (uv[:, 1] - v0) / (v1 - v0)  # row 0 is v = v1
    return torch.tensor(np.stack([x, y], 1), dtype=torch.float32)[None, None]


def sample_vertices(gmap: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Geometry map (3, G, G) sampled bilinearly at ``grid`` (1, 1, N, 2) -> (N, 3)."""
    return F.grid_sample(gmap[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0, :, 0].T


def scale_camera(cam: Camera, size: int) -> Camera:
    """The same camera for a ``size`` x ``size`` image (pixel-centre convention kept)."""
    return cam.scaled(size / cam.width)


def crop_lights(ts):
    """(lights, dome) that lit ``ts``'s crops, for the renderer; InputError for a set without them."""
    lights = ts.lights()
    if not lights:
        raise InputError(f"training set {ts.root}: no lights.json (the lights that lit its crops); the render loss "
                         "needs them: rebuild the set with 'diffcap dataset build', or train with loss.render=0")
    return lights, (ts.dome() if any(L.needs_dome for L in lights) else None)


def neutral_roughness(ts, size: int) -> torch.Tensor:
    """The set's neutral roughness map resampled to (size, size) (area / bilinear, as the textures)."""
    from .data import _resize

    r = torch.from_numpy(np.ascontiguousarray(ts.neutral_maps().roughness, np.float32))[None, None]
    return _resize(r, size)[0, 0].contiguous()


class RenderLoss:
    """Callable ``(G (3, G, G) normalised, T (7, T, T), frame index, generator) -> scalar``."""

    def __init__(self, ts, data, cfg):
        from .render_bridge import PBRRenderer

        self.ts, self.data, self.cfg = ts, data, cfg
        fid0 = data.frame_ids[0]
        if ts.cameras(fid0) is None:
            raise InputError(f"training set {ts.root}: the render loss needs cameras.json per frame")
        lights, dome = crop_lights(ts)
        P, Fc, UV = faces_in_box(ts.template_mesh(), ts.geometry_uv_box)
        self.grid = uv_to_grid(UV, ts.geometry_uv_box)
        N = data.neutral
        self.roughness = neutral_roughness(ts, N.shape[-1])
        maps = PBRMaps(N[:3].permute(1, 2, 0).numpy(), N[6].numpy(), self.roughness.numpy(), N[3:6].permute(1, 2, 0).numpy())
        cam = scale_camera(ts.cameras(fid0)[ts.views[0]], cfg.size)
        self.renderer = PBRRenderer(Fc, UV, P, maps, cam, lights, dome=dome, spp=cfg.spp, vertex_grad=cfg.vertex_grad)
        self.calls = 0

    def __call__(self, G: torch.Tensor, T: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
        d, fid = self.data, self.data.frame_ids[k]
        X = d.norm.inverse(sample_vertices(G, self.grid))  # (M, 3) head frame metres
        R, t = d.poses[k]
        Xw = X @ torch.as_tensor(R, dtype=X.dtype).T + torch.as_tensor(t, dtype=X.dtype)
        if Xw.requires_grad:  # a rare projective sample returns NaN: drop it rather than the step
            Xw.register_hook(lambda g: torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0))
        albedo = T[:3].clamp(0, 1).permute(1, 2, 0)
        normal = T[3:6].permute(1, 2, 0)
        specular = T[6].clamp_min(0)
        cams = self.ts.cameras(fid)
        loss = 0.0
        for _ in range(self.cfg.views):
            v = int(torch.randint(len(d.views), (1,), generator=gen))
            cam = scale_camera(cams[d.views[v]], self.cfg.size)
            self.calls += 1
            img, alpha = self.renderer.render(Xw, albedo, specular, self.roughness, normal, cam, seed=self.calls,
                                              with_alpha=True)
            rgb, m = self.ts.crop(fid, d.views[v])
            tm = torch.from_numpy(np.concatenate([rgb * m[..., None], m[..., None]], -1)).permute(2, 0, 1)[None]
            tm = F.interpolate(tm, size=self.cfg.size, mode="area")[0].permute(1, 2, 0)
            w = alpha.detach().clamp(0, 1) * tm[..., 3]
            loss = loss + ((img - tm[..., :3]).abs().sum(-1) * w).sum() / (3 * w.sum().clamp_min(1.0)) * d.image_scale
        return loss / self.cfg.views
