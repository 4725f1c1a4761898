"""Stage-3 differentiable-render loss: decoded geometry + albedo rendered against the crops.

The decoded geometry map (normalised head frame) is mapped back to metres, sampled at the
template mesh's vertex UVs (bilinear, differentiable), posed with the frame's head pose and
rendered with :class:`~diffcap.asset.render_bridge.MeshRenderer` under the crop's camera and the
training set's point lights (or ``crops.DEFAULT_LIGHTS``); the loss is the L1 difference to the
crop downsampled to ``RenderLossConfig.size``.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..core.errors import InputError
from ..dataset import crops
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


class RenderLoss:
    """Callable ``(G (3, G, G) normalised, T (7, T, T), frame index, generator) -> scalar``."""

    def __init__(self, ts, data, cfg):
        from .render_bridge import MeshRenderer

        self.ts, self.data, self.cfg = ts, data, cfg
        fid0 = data.frame_ids[0]
        if ts.cameras(fid0) is None:
            raise InputError(f"training set {ts.root}: the render loss needs cameras.json per frame")
        P, Fc, UV = faces_in_box(ts.template_mesh(), ts.geometry_uv_box)
        self.grid = uv_to_grid(UV, ts.geometry_uv_box)
        lights = ts.lights() or crops.DEFAULT_LIGHTS
        cam = scale_camera(ts.cameras(fid0)[ts.views[0]], cfg.size)
        alb = data.neutral[:3].permute(1, 2, 0).numpy()
        self.renderer = MeshRenderer(Fc, UV, P, alb, cam, lights, spp=cfg.spp, vertex_grad=cfg.vertex_grad)
        self.calls = 0

    def __call__(self, G: torch.Tensor, T: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
        d, fid = self.data, self.data.frame_ids[k]
        X = d.norm.inverse(sample_vertices(G, self.grid))  # (M, 3) head frame metres
        R, t = d.poses[k]
        Xw = X @ torch.as_tensor(R, dtype=X.dtype).T + torch.as_tensor(t, dtype=X.dtype)
        if Xw.requires_grad:  # a rare projective sample returns NaN: drop it rather than the step
            Xw.register_hook(lambda g: torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0))
        albedo = T[:3].clamp(0, 1).permute(1, 2, 0)
        cams = self.ts.cameras(fid)
        loss = 0.0
        for _ in range(self.cfg.views):
            v = int(torch.randint(len(d.views), (1,), generator=gen))
            cam = scale_camera(cams[d.views[v]], self.cfg.size)
            self.calls += 1
            img = self.renderer.render(Xw, albedo, cam, seed=self.calls)
            rgb, m = self.ts.crop(fid, d.views[v])
            target = F.interpolate(torch.from_numpy(rgb * m[..., None]).permute(2, 0, 1)[None], size=self.cfg.size,
                                   mode="area")[0].permute(1, 2, 0)
            loss = loss + (img - target).abs().mean() * d.image_scale
        return loss / self.cfg.views
