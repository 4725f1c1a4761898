"""Torch side of the training set: tensors at model resolution and triplet sampling.

:class:`AssetData` loads a :class:`diffcap.dataset.layout.TrainingSet` into memory (small sets;
a streaming loader for paper-sized sets is future work) and resamples to the model's sizes:

- ``images``: float32 (F, V, 3, S, S) masked crops times ``image_scale`` (linear RGB).
- ``geometry``: float32 (F, 3, G, G) head-frame geometry, normalised by :class:`GeometryNorm`;
  ``geometry_mask``: float32 (F, 1, G, G).
- ``textures``: float32 (F, 7, T, T); ``neutral``: float32 (7, T, T).

Triplets are drawn with an explicit ``torch.Generator`` so that resuming is bit-for-bit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..core.errors import InputError
from ..dataset.layout import TrainingSet, texture_stack


@dataclass(frozen=True)
class GeometryNorm:
    """Head-frame metres -> normalised [-1, 1]: ``g_n = (X_head - centre) / scale``."""

    centre: tuple[float, float, float]
    scale: float

    def forward(self, x: np.ndarray) -> np.ndarray:
        return (x - np.asarray(self.centre, np.float32)) / self.scale

    def inverse(self, x):
        c = torch.as_tensor(self.centre, dtype=x.dtype, device=x.device) if torch.is_tensor(x) else np.asarray(self.centre)
        if torch.is_tensor(x) and x.ndim == 4:
            c = c.view(1, 3, 1, 1)
        return x * self.scale + c


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-1] == size:
        return x
    mode = "area" if x.shape[-1] > size else "bilinear"
    return F.interpolate(x, size=(size, size), mode=mode, **({} if mode == "area" else {"align_corners": False}))


class AssetData:
    """The training set as tensors (see module doc).

    Args:
        ts: the opened training set; image_size, geometry_size, texture_size: model sizes;
        norm / image_scale: reuse a checkpoint's normalisation (None = compute from train frames).
    """

    def __init__(self, ts: TrainingSet, image_size: int, geometry_size: int, texture_size: int,
                 norm: GeometryNorm | None = None, image_scale: float | None = None):
        self.ts = ts
        self.views = ts.views
        self.frame_ids = [f.id for f in ts.frames]
        self.segments = [f.segment for f in ts.frames]
        self.train_idx = [k for k, f in enumerate(ts.frames) if f.split == "train"]
        self.test_idx = [k for k, f in enumerate(ts.frames) if f.split == "test"]
        if not self.train_idx:
            raise InputError(f"training set {ts.root}: no training frames")
        imgs, geos, gmasks, texs, poses = [], [], [], [], []
        for f in ts.frames:
            vi = []
            for v in ts.views:
                rgb, m = ts.crop(f.id, v)
                vi.append(rgb * m[..., None])
            imgs.append(np.stack(vi))
            P, m = ts.geometry(f.id)
            poses.append(ts.pose(f.id))
            geos.append(P * m[..., None])
            gmasks.append(m)
            texs.append(ts.textures(f.id))
        self.poses = poses
        imgs = torch.from_numpy(np.stack(imgs)).permute(0, 1, 4, 2, 3)  # F, V, 3, S, S
        n, v = imgs.shape[:2]
        imgs = _resize(imgs.reshape(n * v, 3, *imgs.shape[-2:]), image_size).reshape(n, v, 3, image_size, image_size)
        if image_scale is None:
            image_scale = float(0.5 / max(imgs[self.train_idx].mean().item() * 2, 1e-6))
        self.image_scale = image_scale
        self.images = (imgs * image_scale).contiguous()
        geo = np.stack(geos)
        gm = np.stack(gmasks)
        if norm is None:
            tr = geo[self.train_idx][gm[self.train_idx] > 0.5]
            centre = tr.mean(0)
            scale = float(np.abs(tr - centre).max() * 1.1)
            norm = GeometryNorm(tuple(float(c) for c in centre), scale)
        self.norm = norm
        gn = norm.forward(geo) * gm[..., None]
        g = torch.from_numpy(np.ascontiguousarray(gn, np.float32)).permute(0, 3, 1, 2)
        mk = torch.from_numpy(gm.astype(np.float32))[:, None]
        self.geometry = _resize(g, geometry_size).contiguous()
        self.geometry_mask = (_resize(mk, geometry_size) > 0.999).float().contiguous()
        self.geometry = self.geometry * self.geometry_mask
        self.textures = _resize(torch.from_numpy(np.stack(texs)).permute(0, 3, 1, 2), texture_size).contiguous()
        nm = ts.neutral_maps()
        self.neutral_full = torch.from_numpy(texture_stack(nm.albedo, nm.normal, nm.specular)).permute(2, 0, 1).contiguous()
        self.neutral = _resize(self.neutral_full[None], texture_size)[0].contiguous()
        # temporal neighbours within a segment, for geometry triplets
        self._seg_of = {k: self.segments[k] for k in range(n)}

    # -- triplets ------------------------------------------------------------------------------
    def expression_triplet(self, batch: int, gen: torch.Generator):
        """(I^{t,i}, I^{t,j}, I^{s,i}) each (B, 3, S, S): frames t != s, views i != j (train split)."""
        tr = torch.tensor(self.train_idx)
        t = tr[torch.randint(len(tr), (batch,), generator=gen)]
        s = tr[torch.randint(len(tr), (batch,), generator=gen)]
        V = len(self.views)
        i = torch.randint(V, (batch,), generator=gen)
        j = (i + 1 + torch.randint(max(V - 1, 1), (batch,), generator=gen)) % V if V > 1 else i
        return self.images[t, i], self.images[t, j], self.images[s, i]

    def geometry_pair(self, batch: int, window: int, gen: torch.Generator):
        """Frame indices (t, s) (B,) with s temporally close to t (|s - t| <= window, same segment)."""
        tr = self.train_idx
        t = torch.tensor(tr)[torch.randint(len(tr), (batch,), generator=gen)]
        off = torch.randint(-window, window + 1, (batch,), generator=gen)
        s = []
        for tk, ok in zip(t.tolist(), off.tolist()):
            sk = min(max(tk + ok, 0), len(self.frame_ids) - 1)
            s.append(sk if (self._seg_of[sk] == self._seg_of[tk] and sk in self._train_set) else tk)
        return t, torch.tensor(s)

    @property
    def _train_set(self):
        if not hasattr(self, "_ts_cache"):
            self._ts_cache = set(self.train_idx)
        return self._ts_cache

    def frames_batch(self, batch: int, gen: torch.Generator) -> torch.Tensor:
        """Random train frame indices (B,)."""
        tr = torch.tensor(self.train_idx)
        return tr[torch.randint(len(tr), (batch,), generator=gen)]
