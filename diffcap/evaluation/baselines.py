"""Re-implemented baselines of Table 2, trained on the asset's training split (torch).

- :class:`LaineNet` — Laine et al. 2017, "Production-level facial performance capture using deep
  convolutional neural networks": a performer-specific CNN (pairs of 3x3 convolutions, the second
  of stride 2, leaky ReLU, dropout before the dense layer) regressing the coefficients of a PCA
  basis of the training meshes; a fixed linear output layer (the basis, scaled by its singular
  values) turns them into the mesh. Trained on the squared vertex error with input jitter
  (shifts, brightness). Here the mesh is the geometry map's mesh texels (the asset's own mesh
  representation) and every view's crop is a training input; Laine used one frontal camera.
- :class:`DAM` — Lombardi et al. 2018, Deep Appearance Models: a VAE whose encoder sees the
  geometry and the texture, whose decoder produces the geometry and a *view-conditioned* texture
  (the latent and the viewing direction in the head frame), trained on reconstruction + KL;
  then an image encoder regresses the VAE's latent mean from a crop and drives the decoder.
  Departure: DAM's targets are per-view unwrapped textures; our training set stores one
  stabilized texture per frame, so the view-conditioned decoder is trained on that texture.
- Trivial baselines: the mean training geometry map and the neutral texture stack.

Selection: every ``eval_interval`` steps the geometry RMSE on the *validation* frames
(:func:`split_indices`; never the test frames) decides the kept weights.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..asset.nets import Decoder, Encoder, GaussianHead, kl_divergence, reparameterize
from ..asset.train import jitter_crops


def split_indices(data) -> tuple[list[int], list[int], list[int]]:
    """(fit, validation, test) frame indices of an :class:`~diffcap.asset.data.AssetData`: the
    asset's own split (:func:`diffcap.asset.splits.split_frames`: train, val, test by segment),
    so the baselines select on the frames the asset selects on and are tested on the same."""
    return list(data.train_idx), list(data.val_idx), list(data.test_idx)


def masked_rmse(a: torch.Tensor, b: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """RMSE over mask texels and channels of (B, 3, G, G) maps with mask (B, 1, G, G)."""
    return torch.sqrt(((a - b) ** 2 * m).sum() / (m.sum() * a.shape[1]).clamp_min(1))


def view_directions(data) -> torch.Tensor:
    """Unit directions (F, V, 3) from the head to each view's camera, head frame (zeros without cameras)."""
    out = torch.zeros(len(data.frame_ids), len(data.views), 3)
    for k, fid in enumerate(data.frame_ids):
        cams = data.ts.cameras(fid)
        if cams is None:
            continue
        R, t = data.poses[k]
        for v, name in enumerate(data.views):
            d = R.T @ (cams[name].center - t)
            out[k, v] = torch.as_tensor(d / max(np.linalg.norm(d), 1e-9), dtype=torch.float32)
    return out


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LaineConfig:
    """Laine et al. 2017 re-implementation."""

    pca: int = 32
    """PCA components of the training meshes (at most fit frames - 1)."""
    channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    """Widths of the convolution pairs (each pair halves the image)."""
    dropout: float = 0.2
    """Dropout before the dense layer."""
    steps: int = 400
    """Adam steps."""
    batch_size: int = 8
    """Crops per step."""
    lr: float = 1e-3
    """Learning rate."""
    shift_px: int = 2
    """Largest random input shift, pixels (augmentation)."""
    brightness: float = 0.1
    """Largest relative brightness change (augmentation)."""
    eval_interval: int = 50
    """Steps between validation evaluations."""


class LaineNet(nn.Module):
    """Crop (B, 3, S, S) -> geometry map (B, 3, G, G) through a fixed PCA output layer."""

    def __init__(self, image_size: int, geometry_size: int, n_pca: int, cfg: LaineConfig):
        super().__init__()
        layers, c = [], 3
        for co in cfg.channels:
            layers += [nn.Conv2d(c, co, 3, padding=1), nn.LeakyReLU(0.2), nn.Conv2d(co, co, 3, stride=2, padding=1),
                       nn.LeakyReLU(0.2)]
            c = co
        self.conv = nn.Sequential(*layers)
        side = image_size // 2 ** len(cfg.channels)
        self.drop = nn.Dropout(cfg.dropout)
        self.fc = nn.Linear(c * side * side, n_pca)
        nn.init.zeros_(self.fc.bias)
        self.G = geometry_size
        self.register_buffer("mean", torch.zeros(3 * geometry_size ** 2))
        self.register_buffer("basis", torch.zeros(n_pca, 3 * geometry_size ** 2))
        self.register_buffer("img_mean", torch.zeros(3, image_size, image_size))
        self.register_buffer("img_std", torch.ones(()))

    def set_pca(self, train_geometry: torch.Tensor) -> None:
        """PCA of (N, 3, G, G) training maps: mean and the first components scaled by sigma / sqrt(N)."""
        X = train_geometry.flatten(1).double()
        mu = X.mean(0)
        U, S, Vh = torch.linalg.svd(X - mu, full_matrices=False)
        k = self.basis.shape[0]
        self.mean.copy_(mu.float())
        self.basis.copy_((Vh[:k] * (S[:k, None] / math.sqrt(len(X)))).float())

    def set_input_norm(self, train_images: torch.Tensor) -> None:
        """Standardise the input: subtract the training crops' mean image, divide by their std."""
        X = train_images.flatten(0, -4).double()
        self.img_mean.copy_(X.mean(0).float())
        self.img_std.fill_(float((X - X.mean(0)).std()))

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        c = self.fc(self.drop(self.conv((img - self.img_mean) / self.img_std).flatten(1)))
        return (self.mean + c @ self.basis).view(-1, 3, self.G, self.G)


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DAMConfig:
    """Lombardi et al. 2018 (Deep Appearance Model) re-implementation."""

    z: int = 32
    """Latent size (DAM: 128)."""
    geo_channels: list[int] = field(default_factory=lambda: [16, 32])
    """Geometry encoder / decoder widths."""
    tex_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    """Texture encoder / decoder widths."""
    img_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    """Image encoder widths."""
    kl: float = 1e-3
    """KL weight."""
    vae_steps: int = 300
    """Steps of the VAE."""
    encoder_steps: int = 300
    """Steps of the image encoder (VAE frozen)."""
    batch_size: int = 8
    """Frames (VAE) or crops (image encoder) per step."""
    lr: float = 1e-3
    """Learning rate."""
    eval_interval: int = 50
    """Steps between validation evaluations."""


class DAM(nn.Module):
    """VAE over (geometry, texture) with a view-conditioned texture decoder, plus an image encoder."""

    def __init__(self, image_size: int, geometry_size: int, texture_size: int, cfg: DAMConfig):
        super().__init__()
        self.enc_g = Encoder(3, geometry_size, cfg.geo_channels)
        self.enc_t = Encoder(7, texture_size, cfg.tex_channels)
        self.head = GaussianHead(self.enc_g.out_features + self.enc_t.out_features, {"z": cfg.z})
        self.dec_g = Decoder(cfg.z, 3, geometry_size, list(reversed(cfg.geo_channels)))
        self.dec_t = Decoder(cfg.z + 3, 7, texture_size, list(reversed(cfg.tex_channels)))
        self.enc_i = Encoder(3, image_size, cfg.img_channels)
        self.fc_i = nn.Linear(self.enc_i.out_features, cfg.z)
        self.register_buffer("geo_mean", torch.zeros(3, geometry_size, geometry_size))
        self.register_buffer("tex_mean", torch.zeros(7, texture_size, texture_size))
        self.register_buffer("geo_scale", torch.ones(()))
        self.register_buffer("tex_scale", torch.ones(()))
        self.register_buffer("img_mean", torch.zeros(3, image_size, image_size))
        self.register_buffer("img_std", torch.ones(()))

    def set_statistics(self, G, Gm, T, images) -> None:
        """Means and RMS departures of the training frames: geometry (masked) and texture offsets
        are standardised by them, as the images fed to the image encoder are."""
        self.geo_mean.copy_(G.mean(0))
        self.tex_mean.copy_(T.mean(0))
        self.geo_scale.fill_(max(float(masked_rmse(G, self.geo_mean.expand_as(G), Gm)), 1e-6))
        self.tex_scale.fill_(max(float((T - self.tex_mean).pow(2).mean().sqrt()), 1e-6))
        X = images.flatten(0, -4).double()
        self.img_mean.copy_(X.mean(0).float())
        self.img_std.fill_(max(float((X - X.mean(0)).std()), 1e-6))

    def encode(self, G, T):
        h = torch.cat([self.enc_g((G - self.geo_mean) / self.geo_scale), self.enc_t((T - self.tex_mean) / self.tex_scale)], 1)
        return self.head(h)["z"]

    def decode(self, z, view):
        return (self.dec_g(z) * self.geo_scale + self.geo_mean,
                self.dec_t(torch.cat([z, view], 1)) * self.tex_scale + self.tex_mean)

    def encode_image(self, img):
        return self.fc_i(self.enc_i((img - self.img_mean) / self.img_std))


# ---------------------------------------------------------------------------------------------
class _Log:
    def __init__(self, path: Path):
        self.f = open(path, "w", newline="")
        self.w = csv.writer(self.f)
        self.w.writerow(["step", "phase", "loss", "val_geo_rmse"])

    def row(self, step, phase, loss, val):
        self.w.writerow([step, phase, f"{loss:.6g}", "" if val is None else f"{val:.6g}"])
        self.f.flush()

    def close(self):
        self.f.close()


@torch.no_grad()
def _val_rmse(predict, data, idx) -> float:
    errs = []
    for v in range(len(data.views)):
        errs.append(float(masked_rmse(predict(data.images[idx, v], idx, v), data.geometry[idx], data.geometry_mask[idx])))
    return float(np.mean(errs))


def train_laine(data, cfg: LaineConfig, seed: int, log_path: Path) -> tuple[LaineNet, dict]:
    """Train :class:`LaineNet` on the fit frames; keep the weights with the best validation RMSE."""
    fit, val, _ = split_indices(data)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed + 1)
    k = max(1, min(cfg.pca, len(fit) - 1))
    net = LaineNet(data.images.shape[-1], data.geometry.shape[-1], k, cfg)
    net.set_pca(data.geometry[fit])
    net.set_input_norm(data.images[fit])
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    V = len(data.views)
    best, best_state, log = math.inf, None, _Log(log_path)
    predict = lambda img, idx, v: net(img)  # noqa: E731
    for step in range(1, cfg.steps + 1):
        net.train()
        f = torch.tensor(fit)[torch.randint(len(fit), (cfg.batch_size,), generator=gen)]
        v = torch.randint(V, (cfg.batch_size,), generator=gen)
        pred = net(jitter_crops(data.images[f, v], cfg.shift_px, cfg.brightness, gen))
        loss = masked_rmse(pred, data.geometry[f], data.geometry_mask[f]) ** 2
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % cfg.eval_interval == 0 or step == cfg.steps:
            net.eval()
            r = _val_rmse(predict, data, val)
            log.row(step, "fit", loss.item(), r)
            if r < best:
                best, best_state = r, {k2: t.clone() for k2, t in net.state_dict().items()}
    log.close()
    net.load_state_dict(best_state)
    return net.eval(), {"val_geo_rmse": best, "pca_components": k}


def train_dam(data, cfg: DAMConfig, seed: int, log_path: Path) -> tuple[DAM, dict]:
    """Train the DAM VAE, then its image encoder; keep the encoder with the best validation RMSE."""
    fit, val, _ = split_indices(data)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed + 1)
    S, G, T = data.images.shape[-1], data.geometry.shape[-1], data.textures.shape[-1]
    net = DAM(S, G, T, cfg)
    net.set_statistics(data.geometry[fit], data.geometry_mask[fit], data.textures[fit], data.images[fit])
    gs, ts_ = net.geo_scale, net.tex_scale
    views = view_directions(data)
    V = len(data.views)
    log = _Log(log_path)
    vae = [p for n, p in net.named_parameters() if not n.startswith(("enc_i", "fc_i"))]
    opt = torch.optim.Adam(vae, lr=cfg.lr)
    for step in range(1, cfg.vae_steps + 1):
        net.train()
        f = torch.tensor(fit)[torch.randint(len(fit), (cfg.batch_size,), generator=gen)]
        v = torch.randint(V, (cfg.batch_size,), generator=gen)
        mu, lv = net.encode(data.geometry[f], data.textures[f])
        Gh, Th = net.decode(reparameterize(mu, lv, True), views[f, v])
        loss = ((masked_rmse(Gh, data.geometry[f], data.geometry_mask[f]) / gs) ** 2
                + (Th - data.textures[f]).abs().mean() / ts_ + cfg.kl * kl_divergence(mu, lv))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % cfg.eval_interval == 0 or step == cfg.vae_steps:
            log.row(step, "vae", loss.item(), None)
    net.eval()
    with torch.no_grad():
        target = net.encode(data.geometry, data.textures)[0]
    for p in vae:
        p.requires_grad_(False)
    opt = torch.optim.Adam(list(net.enc_i.parameters()) + list(net.fc_i.parameters()), lr=cfg.lr)
    best, best_state = math.inf, None
    predict = lambda img, idx, v: net.decode(net.encode_image(img), views[idx, v])[0]  # noqa: E731
    for step in range(1, cfg.encoder_steps + 1):
        net.train()
        f = torch.tensor(fit)[torch.randint(len(fit), (cfg.batch_size,), generator=gen)]
        v = torch.randint(V, (cfg.batch_size,), generator=gen)
        z = net.encode_image(data.images[f, v])
        Gh, _ = net.decode(z, views[f, v])
        loss = F.mse_loss(z, target[f]) + (masked_rmse(Gh, data.geometry[f], data.geometry_mask[f]) / gs) ** 2
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % cfg.eval_interval == 0 or step == cfg.encoder_steps:
            net.eval()
            r = _val_rmse(predict, data, val)
            log.row(cfg.vae_steps + step, "image_encoder", loss.item(), r)
            if r < best:
                best, best_state = r, {k: t.clone() for k, t in net.state_dict().items()}
    log.close()
    net.load_state_dict(best_state)
    net.views = views
    return net.eval(), {"val_geo_rmse": best}


# ---------------------------------------------------------------------------------------------
def save_baseline(path: Path, kind: str, net: nn.Module, cfg, sizes: dict, meta: dict) -> Path:
    """Checkpoint with its model args: kind, config, sizes, weights, training metadata."""
    from ..core.atomic import atomic_path
    from ..core.config import to_dict

    import json

    plain = json.loads(json.dumps({"sizes": sizes, "meta": meta}, default=float))  # loadable with weights_only
    with atomic_path(path) as tmp:
        torch.save({"kind": kind, "config": to_dict(cfg), "state": net.state_dict(), **plain}, tmp)
    return Path(path)


def load_baseline(path: Path, data=None):
    """-> (net in eval mode, meta). DAM gets its view directions from ``data``."""
    from ..core.checkpoint import load_checkpoint
    from ..core.config import from_dict
    from ..core.errors import InputError

    ck = load_checkpoint(path, "cpu", "baseline checkpoint")  # weights_only: no pickled code runs
    if not isinstance(ck, dict) or not {"kind", "sizes", "config", "state"} <= set(ck):
        raise InputError(f"{path}: not a diffcap baseline checkpoint")
    s = ck["sizes"]
    if ck["kind"] == "laine":
        cfg = from_dict(LaineConfig, ck["config"], "laine")
        net = LaineNet(s["image"], s["geometry"], s["pca"], cfg)
    elif ck["kind"] == "lombardi":
        net = DAM(s["image"], s["geometry"], s["texture"], from_dict(DAMConfig, ck["config"], "lombardi"))
    else:
        raise InputError(f"{path}: unknown baseline kind {ck['kind']!r}")
    net.load_state_dict(ck["state"])
    if ck["kind"] == "lombardi" and data is not None:
        net.views = view_directions(data)
    return net.eval(), ck["meta"]
