"""THE bridge between PyTorch and Mitsuba/Dr.Jit (the only module importing both).

:class:`MeshRenderer` renders a fixed-topology face mesh with a diffuse albedo texture under point
lights (the shading model of ``diffcap.dataset.crops``) as a differentiable torch function:
``render(vertices, albedo, camera) -> image``. It is built on ``dr.wrap(source="torch",
target="drjit")``: torch tensors enter Dr.Jit zero-copy, the scene parameters are set, and the
adjoint pass returns texture and vertex gradients to torch.

:class:`PBRRenderer` renders the whole PBR stack (rho_d, rho_s, alpha, tangent-space normal) with
the capture's skin material under any :class:`~diffcap.asset.renderer.LightSpec`: its scene is
:func:`diffcap.asset.renderer.scene_dict`, the one evaluation renders with, so training loss and
evaluation cannot drift apart; only the integrator differs (gradients need the AD integrators).

Integrators: with ``vertex_grad=True`` ``direct_projective`` (handles visibility / silhouettes;
docs/MITSUBA_FINDINGS.md (differentiable rendering) measured it unbiased on welded meshes with smooth normals, 0.87x on meshes
with duplicated seam vertices), else ``prb`` (texture gradients only). The caller must have set
a Mitsuba ``*_ad_rgb`` variant (``diffcap.core.mitsuba_env.init("rgb")``) whose backend matches
the torch device (llvm <-> CPU, cuda <-> CUDA).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..capture.content import SceneContent, ShapeSpec
from ..capture.materials import SurfaceMaterial
from ..core.structures import vertex_normals
from ..dataset import crops
from ..dataset.layout import PointLight
from ..stage.cameras import Camera
from . import renderer as asset_renderer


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
        asset_renderer.set_crop_camera(self.params, cam, self.size)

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


#: ``mi.traverse`` keys of the skin shape's PBR textures (``capture.materials.bsdf_dict``: pplastic in normalmap).
PBR_KEYS = asset_renderer.texture_keys("skin", True)


class PBRRenderer:
    """Differentiable renderer of the asset's skin (one topology) with the full PBR stack.

    Args:
        faces: int (F, 3); uv: float32 (N, 2) OBJ convention; positions: float32 (N, 3) initial world metres.
        maps: initial :class:`~diffcap.core.structures.PBRMaps` (fixes the texture sizes).
        camera: a crop :class:`Camera` (fixes the image size; :meth:`render` may move it) or a stage camera.
        light: a :class:`~diffcap.asset.renderer.LightSpec`; dome: the dome for dome/olat lights.
        spp: samples per pixel; vertex_grad: ``direct_projective`` (vertex + texture gradients) or
            ``prb`` with max_depth 2 (texture gradients only; direct light either way).
    """

    def __init__(self, faces: np.ndarray, uv: np.ndarray, positions: np.ndarray, maps, camera, light,
                 dome=None, spp: int = 8, vertex_grad: bool = True):
        import mitsuba as mi

        self.mi, self.spp = mi, spp
        self.size = (camera.height, camera.width)
        integ = ({"type": "direct_projective", "hide_emitters": True} if vertex_grad
                 else {"type": "prb", "max_depth": 2, "hide_emitters": True})
        P = np.asarray(positions, np.float32)
        F = np.asarray(faces, np.int32)
        mat = SurfaceMaterial(albedo=maps.albedo, specular=maps.specular, roughness=np.maximum(maps.roughness, 1e-3),
                              normal=maps.normal)
        content = SceneContent((ShapeSpec("skin", mat, P, F, np.asarray(uv, np.float32), vertex_normals(P, F)),))
        d = asset_renderer.scene_dict(content, camera, light, dome=dome, spp=spp, integrator=integ)
        self.scene = mi.load_dict(d, optimize=False)
        self.params = mi.traverse(self.scene)
        self.n_vertices = len(P)
        self._fn = self._make_fn()

    def _make_fn(self):
        import drjit as dr

        mi, params, scene = self.mi, self.params, self.scene

        @dr.wrap(source="torch", target="drjit")
        def render(vertices, albedo, specular, roughness, normal_rgb, spp, seed):
            params["skin.vertex_positions"] = vertices.array
            for k, v in (("albedo", albedo), ("specular", specular), ("roughness", roughness), ("normal", normal_rgb)):
                params[PBR_KEYS[k]] = v
            params.update()
            return mi.render(scene, params, spp=spp, seed=seed, seed_grad=seed + 7919)

        return render

    def render(self, vertices: torch.Tensor, albedo: torch.Tensor, specular: torch.Tensor, roughness: torch.Tensor,
               normal: torch.Tensor, camera: Camera | None = None, seed: int = 1) -> torch.Tensor:
        """vertices float32 (N, 3) world metres; albedo (H, W, 3) linear RGB; specular, roughness (H, W);
        normal (H, W, 3) tangent-space in [-1, 1] (renormalised here) -> image float32 (h, w, 3) linear
        radiance. Differentiable in every input (vertices need ``vertex_grad=True``)."""
        if vertices.shape != (self.n_vertices, 3):
            raise ValueError(f"vertices must be ({self.n_vertices}, 3), got {tuple(vertices.shape)}")
        if camera is not None:
            asset_renderer.set_crop_camera(self.params, camera, self.size)
        n = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        img = self._fn(vertices.contiguous(), albedo.contiguous(), specular[..., None].contiguous(),
                       roughness.clamp_min(1e-3)[..., None].contiguous(), ((n + 1) * 0.5).contiguous(),
                       self.spp, int(seed))
        return img[..., :3]
