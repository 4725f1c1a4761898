"""THE bridge between PyTorch and Mitsuba/Dr.Jit (the only module importing both).

:class:`PBRRenderer` renders the asset's skin with the whole PBR stack (rho_d, rho_s, alpha,
tangent-space normal) and the capture's skin material under one
:class:`~diffcap.stage.lighting.LightSpec` or several lit together, as a differentiable torch
function ``render(vertices, albedo, specular, roughness, normal, camera) -> image``. Its scene is
:func:`diffcap.asset.renderer.scene_dict`, the one evaluation renders with, so training loss and
evaluation cannot drift apart; only the integrator differs (gradients need the AD integrators).
It is built on ``dr.wrap(source="torch", target="drjit")``: torch tensors enter Dr.Jit zero-copy,
the scene parameters are set, and the adjoint pass returns texture and vertex gradients to torch.

Integrators: with ``vertex_grad=True`` ``direct_projective`` (handles visibility / silhouettes;
docs/MITSUBA_FINDINGS.md (differentiable rendering) measured it unbiased on welded meshes with smooth normals, 0.87x on meshes
with duplicated seam vertices), else ``prb`` (texture gradients only). The caller must have set
a Mitsuba ``*_ad_rgb`` variant (``diffcap.core.mitsuba_env.init("rgb")``) whose backend matches
the torch device (llvm <-> CPU, cuda <-> CUDA).
"""
from __future__ import annotations

import numpy as np
import torch

from ..capture.content import SceneContent, ShapeSpec
from ..capture.materials import SurfaceMaterial
from ..core.structures import vertex_normals
from ..stage.cameras import Camera
from . import renderer as asset_renderer


#: ``mi.traverse`` keys of the skin shape's PBR textures (``capture.materials.bsdf_dict``: pplastic in normalmap).
PBR_KEYS = asset_renderer.texture_keys("skin", True)


class PBRRenderer:
    """Differentiable renderer of the asset's skin (one topology) with the full PBR stack.

    Args:
        faces: int (F, 3); uv: float32 (N, 2) OBJ convention; positions: float32 (N, 3) initial world metres.
        maps: initial :class:`~diffcap.core.structures.PBRMaps` (fixes the texture sizes).
        camera: a crop :class:`Camera` (fixes the image size; :meth:`render` may move it) or a stage camera.
        light: a :class:`~diffcap.stage.lighting.LightSpec` or a sequence lit together (e.g. a training
            set's ``lights()``); dome: the dome for dome/olat lights.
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
               normal: torch.Tensor, camera: Camera | None = None, seed: int = 1, with_alpha: bool = False):
        """vertices float32 (N, 3) world metres; albedo (H, W, 3) linear RGB; specular, roughness (H, W);
        normal (H, W, 3) tangent-space in [-1, 1] (renormalised here) -> image float32 (h, w, 3) linear
        radiance (with ``with_alpha``: also the coverage float32 (h, w) in [0, 1]). Differentiable in
        every input (vertices need ``vertex_grad=True``). ``seed`` >= 1 fixes the Monte Carlo samples
        of the primal pass (the adjoint pass draws ``seed + 7919``)."""
        if vertices.shape != (self.n_vertices, 3):
            raise ValueError(f"vertices must be ({self.n_vertices}, 3), got {tuple(vertices.shape)}")
        if camera is not None:
            asset_renderer.set_crop_camera(self.params, camera, self.size)
        n = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        img = self._fn(vertices.contiguous(), albedo.contiguous(), specular[..., None].contiguous(),
                       roughness.clamp_min(1e-3)[..., None].contiguous(), ((n + 1) * 0.5).contiguous(),
                       self.spp, int(seed))
        return (img[..., :3], img[..., 3]) if with_alpha else img[..., :3]
