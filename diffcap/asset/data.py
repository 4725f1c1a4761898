"""Torch side of the training set: tensors at model resolution and triplet sampling.

:class:`AssetData` reads a :class:`diffcap.dataset.layout.TrainingSet` once, resampled to the
model's sizes, into arrays held in memory or in raw files of a cache folder read row by row
(sets of thousands of frames: bounded memory). Each array is exposed as :class:`Rows`, indexed like a tensor and
returning float32 tensors of just the indexed frames (in memory they are plain tensors):

- ``images``: float32 (F, V, 3, S, S) masked crops times ``image_scale`` (linear RGB).
- ``geometry``: float32 (F, 3, G, G) head-frame geometry, normalised by :class:`GeometryNorm`;
  ``geometry_mask``: float32 (F, 1, G, G).
- ``textures``: float32 (F, 7, T, T); ``neutral``: float32 (7, T, T); ``texture_face_mask`` and
  ``texture_wrinkle_mask``: float32 (1, T, T) regions the texture metrics are taken over.
- ``train_idx`` / ``val_idx`` / ``test_idx``: the split of :func:`diffcap.asset.splits.split_frames`.

Triplets are drawn with an explicit ``torch.Generator`` so that resuming is bit-for-bit.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..dataset.layout import TrainingSet, texture_stack
from .splits import split_frames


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


def _fill(ts: TrainingSet, shapes: dict, sizes: tuple[int, int, int], cache, workers: int):
    """Read every frame into arrays of ``shapes``: numpy arrays in memory, or (``cache`` a folder)
    raw float32 files there read back row by row (:class:`_FileArray`)."""
    import json

    poses = [None] * len(ts.frames)
    key = {"set": str(Path(ts.root).resolve()), "frames": [f.id for f in ts.frames], "sizes": list(sizes),
           "shapes": {k: list(v) for k, v in shapes.items()},
           "index_mtime_ns": (Path(ts.root) / "index.json").stat().st_mtime_ns}
    files = None
    if cache is not None:
        cache = Path(cache)
        meta = cache / "cache.json"
        if meta.is_file() and json.loads(meta.read_text()) == key:
            return {k: _FileArray(cache / f"{k}.f32", sh) for k, sh in shapes.items()}, [ts.pose(f.id) for f in ts.frames]
        cache.mkdir(parents=True, exist_ok=True)
        meta.unlink(missing_ok=True)
        files = {k: open(cache / f"{k}.f32", "wb") for k in shapes}
        arrays = None
    else:
        arrays = {k: np.zeros(sh, np.float32) for k, sh in shapes.items()}
    loader = torch.utils.data.DataLoader(_FrameReader(ts, sizes), batch_size=None, shuffle=False,
                                         num_workers=workers, collate_fn=_identity)
    for item in loader:  # in frame order
        k = item["k"]
        for name in shapes:
            if files is None:
                arrays[name][k] = item[name]
            else:
                files[name].write(np.ascontiguousarray(item[name], np.float32).tobytes())
        poses[k] = item["pose"]
    if files is not None:
        for f in files.values():
            f.close()
        from ..core.atomic import write_text

        write_text(cache / "cache.json", json.dumps(key))  # last: a half-written cache is rebuilt
        arrays = {k: _FileArray(cache / f"{k}.f32", sh) for k, sh in shapes.items()}
    return arrays, poses


class _FileArray:
    """A raw float32 file of frame rows (shape (F, ...)), read row by row with ``os.pread``: only
    the rows asked for are ever in this process's memory. Indexing: the first index picks frames
    (int, slice, list, array); the rest index the rows as numpy does."""

    def __init__(self, path: Path, shape):
        self.path, self.shape = Path(path), tuple(int(x) for x in shape)
        self.row = int(np.prod(self.shape[1:]))
        self._fd = None

    def __getstate__(self):
        return {"path": self.path, "shape": self.shape, "row": self.row, "_fd": None}

    def __getitem__(self, idx):
        idx = idx if isinstance(idx, tuple) else (idx,)
        first, rest = idx[0], idx[1:]
        ks = np.arange(self.shape[0])[first]
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        scalar = np.ndim(ks) == 0
        ks = np.atleast_1d(ks)
        out = np.empty((len(ks), *self.shape[1:]), np.float32)
        nb = self.row * 4
        for j, k in enumerate(ks.tolist()):
            out[j] = np.frombuffer(os.pread(self._fd, nb, int(k) * nb), np.float32).reshape(self.shape[1:])
        if scalar:
            return out[0][rest] if rest else out[0]
        if not rest:
            return out
        lead = slice(None) if isinstance(first, slice) else np.arange(len(ks))  # arrays pair up as numpy's do
        return out[(lead, *rest)]


def _identity(x):
    return x


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-1] == size:
        return x
    mode = "area" if x.shape[-1] > size else "bilinear"
    return F.interpolate(x, size=(size, size), mode=mode, **({} if mode == "area" else {"align_corners": False}))


def face_texture_mask(ts: TrainingSet, size: int) -> torch.Tensor:
    """float32 (1, T, T) in {0, 1}: texels covered by the template mesh's UV triangles inside the
    set's ``geometry_uv_box`` (the face region; uses no frame data)."""
    import cv2

    m = ts.template_mesh()
    ss = 4 * size  # rasterize supersampled, then keep texels mostly covered
    uv = m.uv[m.face_uv].astype(np.float64)  # (F, 3, 2), v up
    pts = np.stack([uv[..., 0] * ss, (1.0 - uv[..., 1]) * ss], -1)
    canvas = np.zeros((ss, ss), np.uint8)
    cv2.fillPoly(canvas, [np.round(p * 4).astype(np.int32) for p in pts], 1, shift=2)
    u0, v0, u1, v1 = ts.geometry_uv_box
    box = np.zeros_like(canvas)
    box[int((1 - v1) * ss):int(np.ceil((1 - v0) * ss)), int(u0 * ss):int(np.ceil(u1 * ss))] = 1
    cover = cv2.resize((canvas * box).astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    return torch.from_numpy((cover > 0.5).astype(np.float32))[None]


def wrinkle_texture_mask(dyn: torch.Tensor, face: torch.Tensor, fraction: float = 0.2) -> torch.Tensor:
    """float32 (1, T, T): the ``fraction`` of face texels (``face`` (1, T, T)) where the training
    stacks depart most from the neutral, ``dyn`` (T, T) = mean |T - N| over training frames and
    channels: where the wrinkles and blood flow are. Built from the training split only."""
    vals = dyn[face[0] > 0]
    if vals.numel() == 0:
        return face.clone()
    thr = torch.quantile(vals, 1.0 - fraction)
    return ((dyn >= thr) & (face[0] > 0)).float()[None]


class Rows:
    """Frame-indexed rows of a numpy array (in memory or memory-mapped), indexed like a tensor:
    ``rows[idx]`` (int, slice, list or index tensor, then more indices) -> a float32 torch tensor
    copy of just those rows. ``shape`` is the array's."""

    def __init__(self, a: np.ndarray):
        self.a = a

    @property
    def shape(self):
        return torch.Size(self.a.shape)

    def __len__(self):
        return self.a.shape[0]

    def __getitem__(self, idx):
        idx = tuple(i.numpy() if torch.is_tensor(i) else i for i in (idx if isinstance(idx, tuple) else (idx,)))
        return torch.from_numpy(np.array(self.a[idx], np.float32, copy=True))


class _Scaled(Rows):
    """Crop rows times ``image_scale``."""

    def __init__(self, a: np.ndarray, scale: float):
        super().__init__(a)
        self.scale = scale

    def __getitem__(self, idx):
        return super().__getitem__(idx) * self.scale


class _Normalised(Rows):
    """Geometry rows in normalised units (``GeometryNorm.forward``), 0 off the mesh."""

    def __init__(self, a: np.ndarray, mask: np.ndarray, norm: GeometryNorm):
        super().__init__(a)
        self.mask, self.norm = Rows(mask), norm

    def __getitem__(self, idx):
        g, m = super().__getitem__(idx), self.mask[idx]
        c = torch.as_tensor(self.norm.centre, dtype=torch.float32).view(3, 1, 1)
        return (g - c) / self.norm.scale * m


class _FrameReader(torch.utils.data.Dataset):
    """Frame k of a training set at model resolution, as numpy: crops (V, 3, S, S) masked,
    geometry (3, G, G) head-frame metres, geometry mask (1, G, G), textures (7, T, T)."""

    def __init__(self, ts: TrainingSet, sizes: tuple[int, int, int]):
        self.ts, self.sizes = ts, sizes

    def __len__(self):
        return len(self.ts.frames)

    def __getitem__(self, k: int):
        ts, (S, G, T) = self.ts, self.sizes
        fid = ts.frames[k].id
        vi = []
        for v in ts.views:
            rgb, m = ts.crop(fid, v)
            vi.append(rgb * m[..., None])
        img = _resize(torch.from_numpy(np.stack(vi)).permute(0, 3, 1, 2), S)
        P, m = ts.geometry(fid)
        P = torch.from_numpy(np.ascontiguousarray(P * m[..., None])).permute(2, 0, 1)[None]
        mk = (_resize(torch.from_numpy(m.astype(np.float32))[None, None], G) > 0.999).float()
        geo = _resize(P, G) * mk
        tex = _resize(torch.from_numpy(ts.textures(fid)).permute(2, 0, 1)[None], T)
        return {"k": k, "images": img.numpy(), "geometry": geo[0].numpy(), "geometry_mask": mk[0].numpy(),
                "textures": tex[0].numpy(), "pose": ts.pose(fid)}


def _chunks(idx: list[int], n: int = 32):
    for a in range(0, len(idx), n):
        yield idx[a:a + n]


class AssetData:
    """The training set at model resolution (see module doc).

    Every frame is read once (EXR decode + resampling, in ``workers`` DataLoader worker processes
    when > 0) into arrays: in memory when ``cache`` is None, else streamed into raw float32
    files in the folder ``cache`` (reused when they match the set and sizes) that batches read
    back row by row, so a set of thousands of frames trains in bounded memory. Statistics are
    accumulated in chunks for the same reason.

    Args:
        ts: the opened training set; image_size, geometry_size, texture_size: model sizes;
        norm / image_scale: reuse a checkpoint's normalisation (None = compute from train frames);
        cache: folder of the memory-mapped arrays (None = in memory); workers: reader processes.
    """

    def __init__(self, ts: TrainingSet, image_size: int, geometry_size: int, texture_size: int,
                 norm: GeometryNorm | None = None, image_scale: float | None = None,
                 cache: str | os.PathLike | None = None, workers: int = 0):
        self.ts = ts
        self.views = ts.views
        self.frame_ids = [f.id for f in ts.frames]
        self.segments = [f.segment for f in ts.frames]
        self.split = split_frames(ts)
        self.train_idx, self.val_idx, self.test_idx = self.split.train, self.split.val, self.split.test
        n, V = len(ts.frames), len(ts.views)
        S, G, T = image_size, geometry_size, texture_size
        shapes = {"images": (n, V, 3, S, S), "geometry": (n, 3, G, G), "geometry_mask": (n, 1, G, G),
                  "textures": (n, 7, T, T)}
        arrays, self.poses = _fill(ts, shapes, (S, G, T), cache, workers)
        tr = self.train_idx
        if image_scale is None:
            tot = sum(float(arrays["images"][c].astype(np.float64).sum()) for c in _chunks(tr))
            mean = tot / (len(tr) * int(np.prod(shapes["images"][1:])))
            image_scale = float(0.5 / max(mean * 2, 1e-6))
        self.image_scale = image_scale
        if norm is None:
            gm = arrays["geometry_mask"]
            cnt = sum(float(gm[c].sum()) for c in _chunks(tr))
            centre = sum(arrays["geometry"][c].astype(np.float64).sum((0, 2, 3)) for c in _chunks(tr)) / cnt
            dev = max(float((np.abs(arrays["geometry"][c] - centre[None, :, None, None]) * gm[c]).max())
                      for c in _chunks(tr))
            norm = GeometryNorm(tuple(float(c) for c in centre), dev * 1.1)
        self.norm = norm
        self.images = _Scaled(arrays["images"], image_scale)
        self.geometry = _Normalised(arrays["geometry"], arrays["geometry_mask"], norm)
        self.geometry_mask = Rows(arrays["geometry_mask"])
        self.textures = Rows(arrays["textures"])
        if cache is None:  # in memory: plain tensors (the same values a Rows row gives)
            self.images, self.geometry, self.geometry_mask, self.textures = (
                r[:] for r in (self.images, self.geometry, self.geometry_mask, self.textures))
        nm = ts.neutral_maps()
        self.neutral_full = torch.from_numpy(texture_stack(nm.albedo, nm.normal, nm.specular)).permute(2, 0, 1).contiguous()
        self.neutral = _resize(self.neutral_full[None], texture_size)[0].contiguous()
        self.texture_face_mask = face_texture_mask(ts, texture_size)
        dyn = sum((self.textures[c] - self.neutral).abs().sum(0) for c in _chunks(tr)) / len(tr)
        self.texture_wrinkle_mask = wrinkle_texture_mask(dyn.mean(0), self.texture_face_mask)
        # temporal neighbours within a segment, for geometry triplets
        self._seg_of = {k: self.segments[k] for k in range(n)}

    def train_mean(self, name: str) -> torch.Tensor:
        """Mean over the training frames of ``images``/``geometry``/``geometry_mask``/``textures`` (1, ...)."""
        rows, tr = getattr(self, name), self.train_idx
        return (sum(rows[c].double().sum(0) for c in _chunks(tr)) / len(tr)).float()[None]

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
