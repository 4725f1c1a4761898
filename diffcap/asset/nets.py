"""Encoder / decoder blocks shared by the three VAEs (Sec. 5.5, "Implementation details").

Encoder: ``n_down`` (paper: 6) convolutions, kernel 5, stride 2, LeakyReLU after each, then a
linear layer to the latent means and log-variances. Decoder: a linear layer to a
(C, S/2^n_up, S/2^n_up) feature map, then ``n_up`` (paper: 5) stages of [conv 3x3 stride 1 ->
LeakyReLU -> pixel shuffle x2 -> residual block], then a 3x3 output convolution (the paper does
not say how the last features become pixels; this output convolution is our addition).
An optional constant *indicator channel* is concatenated to the input of every decoder
convolution (the expression decoder's, 0 for the performer, Sec. 5.5).

Tensors are (B, C, H, W) float32.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F

SLOPE = 0.2
LOGVAR_INIT = -6.0


@dataclass(frozen=True)
class NetConfig:
    """Sizes of one VAE's encoder and decoder."""

    enc_channels: list[int]
    """Output channels of the stride-2 convolutions (its length is n_down; paper: 6 layers)."""
    dec_channels: list[int]
    """Output channels of the upsampling stages (its length is n_up; paper: 5 stages)."""


def _act():
    return nn.LeakyReLU(SLOPE)


class Encoder(nn.Module):
    """Image (B, C_in, S, S) -> flat features (B, C_last * (S / 2^n_down)^2)."""

    def __init__(self, in_ch: int, size: int, channels: list[int]):
        super().__init__()
        layers, c = [], in_ch
        for co in channels:
            layers += [nn.Conv2d(c, co, 5, stride=2, padding=2), _act()]
            c = co
        self.net = nn.Sequential(*layers)
        side = size // 2 ** len(channels)
        if side < 1 or size % 2 ** len(channels):
            raise ValueError(f"input size {size} not divisible by 2^{len(channels)}")
        self.out_features = c * side * side

    def forward(self, x):
        return self.net(x).flatten(1)


class GaussianHead(nn.Module):
    """Flat features -> (mu, logvar) for each named latent (dict name -> dim)."""

    def __init__(self, in_features: int, latents: dict[str, int]):
        super().__init__()
        self.latents = dict(latents)
        self.fc = nn.Linear(in_features, 2 * sum(self.latents.values()))
        with torch.no_grad():  # start near-deterministic (sigma ~ 0.05): avoids early posterior collapse
            k = 0
            for d in self.latents.values():
                self.fc.bias[k + d:k + 2 * d].fill_(LOGVAR_INIT)
                self.fc.weight[k + d:k + 2 * d].mul_(0.01)
                k += 2 * d

    def forward(self, h):
        out, k = {}, 0
        y = self.fc(h)
        for name, d in self.latents.items():
            out[name] = (y[:, k:k + d], y[:, k + d:k + 2 * d].clamp(-12.0, 8.0))
            k += 2 * d
        return out


class ResBlock(nn.Module):
    def __init__(self, ch: int, extra: int):
        super().__init__()
        self.extra = extra
        self.c1 = nn.Conv2d(ch + extra, ch, 3, padding=1)
        self.c2 = nn.Conv2d(ch + extra, ch, 3, padding=1)

    def forward(self, x, ind):
        y = F.leaky_relu(self.c1(_cat(x, ind, self.extra)), SLOPE)
        y = self.c2(_cat(y, ind, self.extra))
        return F.leaky_relu(x + y, SLOPE)


def _cat(x, ind, extra):
    if not extra:
        return x
    return torch.cat([x, ind.view(-1, 1, 1, 1).expand(x.shape[0], 1, x.shape[2], x.shape[3]).to(x.dtype)], 1)


class Decoder(nn.Module):
    """Latent (B, D) -> image (B, C_out, S, S).

    Args:
        zero_init: zero the output convolution (the decoder starts by predicting 0).
        indicator: concatenate a constant indicator channel to every convolution's input; the
            value is passed to :meth:`forward` (``ind``: (B,) float, default zeros).
    """

    def __init__(self, latent: int, out_ch: int, size: int, channels: list[int], indicator: bool = False,
                 zero_init: bool = False):
        super().__init__()
        n_up = len(channels)
        self.side = size // 2 ** n_up
        if self.side < 1 or size % 2 ** n_up:
            raise ValueError(f"output size {size} not divisible by 2^{n_up}")
        self.extra = 1 if indicator else 0
        self.c0 = channels[0]
        self.fc = nn.Linear(latent, self.c0 * self.side * self.side)
        self.ups = nn.ModuleList()
        self.res = nn.ModuleList()
        c = self.c0
        for co in channels:
            self.ups.append(nn.Conv2d(c + self.extra, 4 * co, 3, padding=1))
            self.res.append(ResBlock(co, self.extra))
            c = co
        self.out = nn.Conv2d(c + self.extra, out_ch, 3, padding=1)
        if zero_init:  # residual decoders (wrinkles, geometry offsets) start at their baseline
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, z, ind=None):
        if ind is None:
            ind = torch.zeros(z.shape[0], device=z.device)
        x = F.leaky_relu(self.fc(z), SLOPE).view(-1, self.c0, self.side, self.side)
        for up, res in zip(self.ups, self.res):
            x = F.pixel_shuffle(F.leaky_relu(up(_cat(x, ind, self.extra)), SLOPE), 2)
            x = res(x, ind)
        return self.out(_cat(x, ind, self.extra))


def reparameterize(mu, logvar, sample: bool):
    """z = mu + sigma * eps when ``sample`` (training), else mu."""
    if not sample:
        return mu
    return mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)


def kl_divergence(mu, logvar):
    """Mean over the batch of KL(N(mu, sigma^2) || N(0, I)), summed over latent dims / dim count."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).mean()


class MLP(nn.Module):
    """Fully connected layers with LeakyReLU between them (none after the last)."""

    def __init__(self, sizes: list[int]):
        super().__init__()
        layers = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                layers.append(_act())
        self.net = nn.Sequential(*layers)

    def forward(self, x):
        return self.net(x)
