"""THE bridge between PyTorch and Mitsuba/Dr.Jit (the only module importing both).

:class:`MeshRenderer` renders a fixed-topology face mesh with a diffuse albedo texture under point
lights (the shading model of ``diffcap.dataset.crops``) as a differentiable torch function:
``render(vertices, albedo, camera) -> image``. It is built on ``dr.wrap(source="torch",
target="drjit")``: torch tensors enter Dr.Jit zero-copy, the scene parameters are set, and the
adjoint pass returns texture and vertex gradients to torch.

Integrators: with ``vertex_grad=True`` ``direct_projective`` (handles visibility / silhouettes;
MITSUBA_NOTES section 5 measured it unbiased on welded meshes with smooth normals, 0.87x on meshes
with duplicated seam vertices), else ``prb`` (texture gradients only). The caller must have set
a Mitsuba ``*_ad_rgb`` variant (``diffcap.core.mitsuba_env.init("rgb")``) whose backend matches
the torch device (llvm <-> CPU, cuda <-> CUDA).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..dataset import crops
from ..dataset.layout import Camera, PointLight


class MeshRenderer:
    """Differentiable renderer of one mesh topology.

    Args:
        faces: int (F, 3) triangle indices (one UV per vertex; weld seams for vertex gradients).
        uv: float32 (N, 2) per-vertex texture coordinates, OBJ convention (v up).
        positions: float32 (N, 3) initial world positions (metres).
        albedo: float32 (H, W, 3) initial texture (fixes the texture size).
        camera: initial :class:`Camera` (fixes the image size).
        lights: point lights; spp: samples per pixel; vertex_grad: see module doc.
    """

    def __init__(self, faces: np.ndarray, uv: np.ndarray, positions: np.ndarray, albedo: np.ndarray,
                 camera: Camera, lights: Sequence[PointLight] = crops.DEFAULT_LIGHTS, spp: int = 8,
                 vertex_grad: bool = True):
        import mitsuba as mi

        self.mi = mi
        self.spp = spp
        self.size = (camera.height, camera.width)
        integ = {"type": "direct_projective"} if vertex_grad else {"type": "prb", "max_depth": 2}
        mesh = crops.face_mesh(positions, faces, uv, albedo)
        self.scene = mi.load_dict(crops.scene_dict(mesh, camera, lights, spp, integrator=integ), optimize=False)
        self.params = mi.traverse(self.scene)
        self.kv, self.kt = "face.vertex_positions", "face.bsdf.reflectance.data"
        self.n_vertices = len(positions)
        self._fn = self._make_fn()

    def set_camera(self, cam: Camera) -> None:
        """Move the sensor (same image size) without rebuilding the scene."""
        if (cam.height, cam.width) != self.size:
            raise ValueError(f"camera is {cam.width}x{cam.height}, renderer was built for {self.size[1]}x{self.size[0]}")
        d = crops.sensor_dict(cam, self.spp)
        self.params["sensor.to_world"] = d["to_world"]
        self.params["sensor.x_fov"] = float(np.degrees(2 * np.arctan(0.5 * cam.width / cam.K[0, 0])))
        self.params.update()

    def _make_fn(self):
        import drjit as dr

        mi, params, scene, kv, kt = self.mi, self.params, self.scene, self.kv, self.kt

        @dr.wrap(source="torch", target="drjit")
        def render(vertices, albedo, spp, seed):
            params[kv] = vertices.array
            params[kt] = albedo
            params.update()
            return mi.render(scene, params, spp=spp, seed=seed, seed_grad=seed + 7919)

        return render

    def render(self, vertices: torch.Tensor, albedo: torch.Tensor, camera: Camera | None = None,
               seed: int = 1) -> torch.Tensor:
        """Render: vertices float32 (N, 3) world metres, albedo float32 (H, W, 3) linear RGB
        (row 0 at v = 1) -> image float32 (h, w, 3) linear RGB. Differentiable in both inputs
        (vertex gradients need ``vertex_grad=True``). ``seed`` >= 1 fixes the Monte Carlo samples."""
        if vertices.shape != (self.n_vertices, 3):
            raise ValueError(f"vertices must be ({self.n_vertices}, 3), got {tuple(vertices.shape)}")
        if camera is not None:
            self.set_camera(camera)
        return self._fn(vertices.contiguous(), albedo.contiguous(), self.spp, int(seed))
