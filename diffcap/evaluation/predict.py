"""Every method's prediction of one held-out frame from one crop, as plain arrays (torch side).

A :class:`Prediction` holds the geometry map in the asset's normalised units and the texture
stack at the model's texture size and at the neutral's full size. Methods:

==================  ===========================================================================
ours                the trained asset, Eq. 19, at the checkpoint its training selected on validation (best.pt)
ours_static_tex     same geometry, the neutral textures for every frame (static textures, Fig. 15)
no_wrinkle_maps     an asset trained without wrinkle maps (``model.wrinkle_maps=false``): its texture
                    VAE predicts the stack directly, upsampled as a whole (no full-resolution neutral
                    detail), Sec. 7.3
no_disentangle      an asset trained without the expression/view terms (L_exp, L_view, L_cro = 0)
no_pose_aug         an asset trained without augmentation and pose terms (L_geo, L_pos = 0), Z_p of size 1
laine               :class:`~diffcap.evaluation.baselines.LaineNet`; neutral textures
lombardi            :class:`~diffcap.evaluation.baselines.DAM`; its view-conditioned texture, upsampled
mean_shape          the mean training geometry map; neutral textures
==================  ===========================================================================
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..asset.texture import upsample_stack

METHODS = ("ours", "ours_static_tex", "no_wrinkle_maps", "no_disentangle", "no_pose_aug", "laine", "lombardi",
           "mean_shape")
ASSETS = ("ours", "no_wrinkle_maps", "no_disentangle", "no_pose_aug")
"""Methods that are trained assets (each its own ``diffcap train`` run)."""


@dataclass(frozen=True)
class Prediction:
    """Fields: geometry float32 (G, G, 3) normalised head frame; textures float32 (T, T, 7) (albedo,
    normal, specular) at the model size; full float32 (H, W, 7) at the neutral's size."""

    geometry: np.ndarray
    textures: np.ndarray
    full: np.ndarray


def _np(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().float().permute(1, 2, 0).cpu().numpy())


class Predictor:
    """Predictions of every available method. ``assets``: name -> trained FacialAsset (:data:`ASSETS`);
    ``laine``, ``dam``: baseline nets (or None); ``data``: the AssetData."""

    def __init__(self, data, assets: dict, laine=None, dam=None):
        self.data, self.assets, self.laine, self.dam = data, assets, laine, dam
        self.neutral_full = data.neutral_full.float()
        self.mean_shape = data.geometry[data.train_idx].mean(0)

    def methods(self) -> list[str]:
        have = {"mean_shape"} | ({"laine"} if self.laine is not None else set()) | (
            {"lombardi"} if self.dam is not None else set())
        if "ours" in self.assets:
            have |= {"ours_static_tex"}
        have |= {k for k in ASSETS if k in self.assets}
        return [m for m in METHODS if m in have]

    @torch.no_grad()
    def predict(self, method: str, k: int, v: int, image: torch.Tensor | None = None,
                view_dir: np.ndarray | None = None) -> Prediction:
        """Frame index k, view index v; or another crop ``image`` (3, S, S), scaled like the set's,
        seen from ``view_dir`` (3,) (unit, head frame; only DAM's texture decoder uses it)."""
        d = self.data
        img = (d.images[k, v] if image is None else image)[None]
        neutral = d.neutral[None]
        if method in ASSETS or method == "ours_static_tex":
            model = self.assets["ours" if method == "ours_static_tex" else method]
            G, W, T = model.infer(img)
            if method == "ours_static_tex":
                T, full = neutral, self.neutral_full[None]
            else:
                full = model.tex.full(W, self.neutral_full)
        elif method == "laine":
            G, T, full = self.laine(img), neutral, self.neutral_full[None]
        elif method == "lombardi":
            view = self.dam.views[k, v][None] if view_dir is None else torch.as_tensor(view_dir, dtype=torch.float32)[None]
            G, T = self.dam.decode(self.dam.encode_image(img), view)
            full = upsample_stack(T, self.neutral_full.shape[-2:])
        elif method == "mean_shape":
            G, T, full = self.mean_shape[None], neutral, self.neutral_full[None]
        else:
            raise ValueError(f"unknown method {method!r}")
        return Prediction(_np(G[0]), _np(T[0]), _np(full[0]))


def crop_tensor(rgb: np.ndarray, mask: np.ndarray, size: int, scale: float) -> torch.Tensor:
    """A rendered crop (S, S, 3) linear + coverage (S, S) -> (3, size, size) masked, resampled and
    scaled as :class:`~diffcap.asset.data.AssetData` prepares its images."""
    x = torch.from_numpy(np.ascontiguousarray(rgb * mask[..., None], np.float32)).permute(2, 0, 1)[None]
    if x.shape[-1] != size:
        x = F.interpolate(x, size=(size, size), mode="area") if x.shape[-1] > size else \
            F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
    return x[0] * scale
