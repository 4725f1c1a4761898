"""Texture stabilization (Sec. 4.2, Eqs. 1-5): a U-Net Phi removes the small temporal drift left in
the merged UV textures.

From a frame's diffuse albedo T_t (with the neutral albedo N and an initial flow F0_t
concatenated as input) Phi predicts a warp field F_t = F0_t + dF_t to the neutral frame and a
wrinkle map W_t:

    L_fid = | F_t(T_t) - W_t * N |_1                       (Eq. 2, masked mean, multi-scale)
    L_tem = | W_t - W_{t+1} |_1                            (Eq. 3, consecutive frames)
    L_dis = |F_t|_2^2 + |grad F_t|_2^2                     (Eq. 4, mean over texels)
    L     = w_fid L_fid + w_tem L_tem + w_dis L_dis        (Eq. 5, weights in StabilizeConfig)

F0_t is OpenCV's DIS optical flow from N to T_t on 8-bit sRGB luminance (``init_flow="dis"``).
Measured here: a U-Net fed only (T_t, N) did not learn to align within CPU training budgets
(ratio ~1.0 after 300 steps on 64^2 textures, while direct per-frame optimisation of the same
loss reached 4x), so Phi refines a classical flow rather than computing one from scratch;
``init_flow="none"`` gives the plain network.

Conventions: textures are UV images (row 0 at v = 1) as torch float32 (B, C, H, W) inside and
numpy (H, W, C) outside. A warp field is float32 (H, W, 2) in *texels*, (dx along +column,
dy along +row); ``F(T)(x) = T(x + F(x))`` (bilinear, border-clamped; ``warp`` below). W_t has 3
channels (wrinkle shading and blood-flow colour), is a positive multiplier ``exp(0.5 tanh(.))``
and is predicted at 1/``wrinkle_stride`` resolution, F_t at 1/``flow_stride`` (both bilinearly
upsampled): both are smooth at the scale of the drift, so neither can explain pores by itself.
L_fid is evaluated on an image pyramid (``fid_levels``) so that drifts of a few texels stay
inside the loss's basin. The same F_t is applied to the specular and normal maps (normals are
re-normalised).

Validation (:func:`residual_misalignment`): with textures made by drifting known aligned ones,
``T_t(x) = G_t(x + d_t(x))``, the stabilized texture is ``G_t(x + F(x) + d(x + F(x)))``, so the
residual misalignment is ``|F(x) + d(x + F(x))|`` in texels (before: ``|d(x)|``).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as Fn

from ...core.errors import InputError


@dataclass(frozen=True)
class StabilizeConfig:
    """Phi's architecture and training (eval/stabilize_*.toml)."""

    base_channels: int = 16
    """U-Net channels at full resolution (doubled per level)."""
    levels: int = 3
    """U-Net down-sampling levels."""
    flow_stride: int = 4
    """F_t is predicted at 1/flow_stride resolution and upsampled."""
    wrinkle_stride: int = 4
    """W_t is predicted at 1/wrinkle_stride resolution and upsampled."""
    max_flow: float = 8.0
    """|F_t| is bounded by this many texels (tanh)."""
    w_fid: float = 1.0
    """Weight of L_fid."""
    w_tem: float = 0.5
    """Weight of L_tem."""
    w_dis: float = 1e-3
    """Weight of L_dis (texels^2)."""
    fid_levels: int = 3
    """Pyramid levels of L_fid (1 = full resolution only)."""
    iterations: int = 400
    """Adam steps."""
    lr: float = 2e-3
    """Adam learning rate."""
    batch_pairs: int = 2
    """Consecutive frame pairs per step."""
    init_flow: str = "dis"
    """``dis``: Phi refines OpenCV DIS optical flow (N -> T_t); ``none``: Phi predicts F_t alone."""
    seed: int = 0
    """Weight init and batch order."""
    threads: int = 1
    """torch CPU threads while training (0 = leave torch's default; oversubscribed small boxes
    run many times slower with more threads)."""


class _Block(nn.Sequential):
    def __init__(self, cin: int, cout: int):
        super().__init__(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(4 if cout % 4 == 0 else 1, cout),
                         nn.LeakyReLU(0.1), nn.Conv2d(cout, cout, 3, padding=1), nn.LeakyReLU(0.1))


class StabilizerNet(nn.Module):
    """Phi: (T_t, N) -> (F_t, W_t).

    Input: float32 (B, 8, H, W): albedo of the frame and of the neutral (linear RGB), and the
    initial flow F0 (texels, divided by ``max_flow``).
    Output: flow float32 (B, 2, H, W) texels (F0 + dF), wrinkle float32 (B, 3, H, W) > 0.
    H and W must be divisible by 2^levels and by both strides.
    """

    def __init__(self, cfg: StabilizeConfig = StabilizeConfig()):
        super().__init__()
        self.cfg = cfg
        c = cfg.base_channels
        chans = [c * 2 ** k for k in range(cfg.levels + 1)]
        self.inc = _Block(8, chans[0])
        self.down = nn.ModuleList(_Block(chans[k], chans[k + 1]) for k in range(cfg.levels))
        self.up = nn.ModuleList(_Block(chans[k + 1] + chans[k], chans[k]) for k in reversed(range(cfg.levels)))
        self.flow_head = nn.Conv2d(chans[0], 2, 3, padding=1)
        self.wrinkle_head = nn.Conv2d(chans[0], 3, 3, padding=1)
        for head in (self.flow_head, self.wrinkle_head):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        H, W = x.shape[-2:]
        f0 = x[:, 6:8] * self.cfg.max_flow
        feats = [self.inc(x)]
        for blk in self.down:
            feats.append(blk(Fn.avg_pool2d(feats[-1], 2)))
        y = feats[-1]
        for blk, skip in zip(self.up, reversed(feats[:-1])):
            y = blk(torch.cat([Fn.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False), skip], 1))
        fs, ws = self.cfg.flow_stride, self.cfg.wrinkle_stride
        flow = self.cfg.max_flow * torch.tanh(self.flow_head(Fn.avg_pool2d(y, fs) if fs > 1 else y))
        wr = torch.exp(0.5 * torch.tanh(self.wrinkle_head(Fn.avg_pool2d(y, ws) if ws > 1 else y)))
        flow = Fn.interpolate(flow, size=(H, W), mode="bilinear", align_corners=False) if fs > 1 else flow
        wr = Fn.interpolate(wr, size=(H, W), mode="bilinear", align_corners=False) if ws > 1 else wr
        return f0 + flow, wr


# ------------------------------------------------------------------------------ warping

def _grid(flow: torch.Tensor) -> torch.Tensor:
    """Texel displacement (B, 2, H, W) -> grid_sample grid (B, H, W, 2) (align_corners=False)."""
    B, _, H, W = flow.shape
    ys = torch.arange(H, dtype=flow.dtype, device=flow.device)
    xs = torch.arange(W, dtype=flow.dtype, device=flow.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    x = gx[None] + flow[:, 0]
    y = gy[None] + flow[:, 1]
    return torch.stack([(2 * x + 1) / W - 1, (2 * y + 1) / H - 1], dim=-1)


def warp(tex: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """``F(T)(x) = T(x + F(x))``: tex (B, C, H, W), flow (B, 2, H, W) texels -> (B, C, H, W)."""
    return Fn.grid_sample(tex, _grid(flow), mode="bilinear", padding_mode="border", align_corners=False)


def warp_np(tex: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """numpy version of :func:`warp`: tex (H, W) or (H, W, C), flow (H, W, 2) texels."""
    H, W = flow.shape[:2]
    gy, gx = np.mgrid[0:H, 0:W].astype(np.float32)
    return cv2.remap(np.ascontiguousarray(tex, np.float32), gx + flow[..., 0].astype(np.float32),
                     gy + flow[..., 1].astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def smooth_drift(size: int, amplitude: float, seed: int, cells: int = 4) -> np.ndarray:
    """A smooth random UV drift float32 (size, size, 2) in texels with RMS magnitude ``amplitude``
    (bicubic upsampling of a ``cells`` x ``cells`` random field)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD21F7]))
    low = rng.standard_normal((cells, cells, 2)).astype(np.float32)
    d = cv2.resize(low, (size, size), interpolation=cv2.INTER_CUBIC)
    rms = float(np.sqrt(np.mean(np.sum(d ** 2, axis=-1))))
    return (d * (amplitude / max(rms, 1e-9))).astype(np.float32)


def residual_misalignment(flow: np.ndarray, drift: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """Misalignment left after stabilizing a drifted texture, in texels.

    Args:
        flow: float (H, W, 2) the predicted warp F; drift: float (H, W, 2) the injected d.
        mask: bool/float (H, W) texels to measure (default all).

    Returns:
        ``{"before_mean", "after_mean", "before_p95", "after_p95", "ratio"}`` (ratio = before/after mean).
    """
    r = flow + warp_np(drift, flow)
    m = np.ones(flow.shape[:2], bool) if mask is None else np.asarray(mask) > 0.5
    b = np.linalg.norm(drift, axis=-1)[m]
    a = np.linalg.norm(r, axis=-1)[m]
    return {"before_mean": float(b.mean()), "after_mean": float(a.mean()), "before_p95": float(np.percentile(b, 95)),
            "after_p95": float(np.percentile(a, 95)), "ratio": float(b.mean() / max(a.mean(), 1e-12))}


# ------------------------------------------------------------------------------ losses / training

def _masked_l1(a: torch.Tensor, b: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return ((a - b).abs() * m).sum() / (m.sum() * a.shape[1]).clamp_min(1.0)


def losses(net: StabilizerNet, T: torch.Tensor, N: torch.Tensor, mask: torch.Tensor,
           cfg: StabilizeConfig, F0: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Eqs. 2-5 for a batch of consecutive pairs.

    Args:
        T: float32 (B, 2, 3, H, W) albedo of frames (t, t+1); N: float32 (1, 3, H, W) neutral;
        mask: float32 (1, 1, H, W) valid texels; F0: float32 (B, 2, 2, H, W) initial flows or None.
    """
    B = T.shape[0]
    x = T.reshape(2 * B, 3, *T.shape[-2:])
    f0 = torch.zeros_like(x[:, :2]) if F0 is None else F0.reshape(2 * B, 2, *T.shape[-2:])
    inp = torch.cat([x, N.expand(2 * B, -1, -1, -1), f0 / cfg.max_flow], 1)
    flow, wr = net(inp)
    S = warp(x, flow)
    target = wr * N
    mw = warp(mask.expand(2 * B, -1, -1, -1), flow) * mask
    l_fid = 0.0
    s, tg, mm = S, target, mw
    for lvl in range(cfg.fid_levels):
        l_fid = l_fid + _masked_l1(s, tg, mm)
        if lvl + 1 < cfg.fid_levels:
            s, tg, mm = (Fn.avg_pool2d(a, 2) for a in (s, tg, mm))
    l_fid = l_fid / cfg.fid_levels
    wr2 = wr.reshape(B, 2, 3, *wr.shape[-2:])
    l_tem = _masked_l1(wr2[:, 0], wr2[:, 1], mask.expand(B, -1, -1, -1))
    gx = flow[..., :, 1:] - flow[..., :, :-1]
    gy = flow[..., 1:, :] - flow[..., :-1, :]
    l_dis = (flow ** 2).mean() + (gx ** 2).mean() + (gy ** 2).mean()
    total = cfg.w_fid * l_fid + cfg.w_tem * l_tem + cfg.w_dis * l_dis
    return {"total": total, "fid": l_fid, "tem": l_tem, "dis": l_dis}


def initial_flows(albedo: np.ndarray, neutral: np.ndarray, mask: np.ndarray | None, cfg: StabilizeConfig) -> np.ndarray:
    """F0 per frame, float32 (T, H, W, 2) texels: DIS optical flow from the neutral to each frame
    (``N(x) ~ T_t(x + F0(x))``), or zeros with ``init_flow="none"``."""
    T, H, W = albedo.shape[:3]
    if cfg.init_flow == "none":
        return np.zeros((T, H, W, 2), np.float32)
    if cfg.init_flow != "dis":
        raise InputError(f"stabilize: init_flow must be 'dis' or 'none', got {cfg.init_flow!r}")
    from ...core.preview import linear_to_srgb8

    lum = lambda a: np.asarray(a, np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)  # noqa: E731
    ln = lum(neutral)
    m = np.ones((H, W), bool) if mask is None else np.asarray(mask) > 0.5
    exposure = 0.9 / max(float(np.percentile(ln[m], 99)), 1e-6)
    n8 = linear_to_srgb8(ln, exposure)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    dis.setFinestScale(0)
    dis.setPatchSize(8)
    dis.setPatchStride(2)
    return np.stack([dis.calc(n8, linear_to_srgb8(lum(a), exposure), None) for a in albedo]).astype(np.float32)


def _to_t(a: np.ndarray) -> torch.Tensor:
    a = np.asarray(a, np.float32)
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1) if a.ndim == 3 else a[None]))


def check_inputs(albedo: np.ndarray, neutral: np.ndarray, mask: np.ndarray | None, cfg: StabilizeConfig):
    """Validate (T, H, W, 3) albedo, (H, W, 3) neutral and (H, W) mask; raise InputError."""
    if albedo.ndim != 4 or albedo.shape[-1] != 3:
        raise InputError(f"stabilize: albedo must be (T, H, W, 3), got {albedo.shape}")
    if neutral.shape != albedo.shape[1:]:
        raise InputError(f"stabilize: neutral albedo {neutral.shape} does not match frames {albedo.shape[1:]}")
    if mask is not None and mask.shape != albedo.shape[1:3]:
        raise InputError(f"stabilize: mask {mask.shape} does not match textures {albedo.shape[1:3]}")
    if len(albedo) < 2:
        raise InputError(f"stabilize: need at least 2 frames (L_tem pairs consecutive ones), got {len(albedo)}")
    H, W = albedo.shape[1:3]
    div = math.lcm(2 ** cfg.levels, cfg.flow_stride, cfg.wrinkle_stride, 2 ** (cfg.fid_levels - 1))
    if H % div or W % div:
        raise InputError(f"stabilize: texture size {W}x{H} must be divisible by {div}")
    if not (np.isfinite(albedo).all() and np.isfinite(neutral).all()):
        raise InputError("stabilize: textures hold NaN/Inf")


def train(albedo: np.ndarray, neutral: np.ndarray, mask: np.ndarray | None = None,
          cfg: StabilizeConfig = StabilizeConfig(), progress=None) -> tuple[StabilizerNet, list[dict]]:
    """Train Phi on one sequence (unsupervised: no drift is known).

    Args:
        albedo: float32 (T, H, W, 3) frames in time order; neutral: float32 (H, W, 3); mask: (H, W).
        progress: optional callable wrapping ``range`` (e.g. ``runfolder.progress``).

    Returns:
        (net in eval mode, loss history: one dict per 10 steps with total/fid/tem/dis).
    """
    check_inputs(albedo, neutral, mask, cfg)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = StabilizerNet(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    T = torch.from_numpy(np.ascontiguousarray(albedo.transpose(0, 3, 1, 2), np.float32))
    F0 = torch.from_numpy(np.ascontiguousarray(initial_flows(albedo, neutral, mask, cfg).transpose(0, 3, 1, 2)))
    N = _to_t(neutral)[None]
    M = _to_t(np.ones(albedo.shape[1:3], np.float32) if mask is None else (np.asarray(mask) > 0.5).astype(np.float32))[None]
    n_pairs = len(albedo) - 1
    hist = []
    steps = range(cfg.iterations) if progress is None else progress(range(cfg.iterations))
    for it in steps:
        starts = rng.choice(n_pairs, size=min(cfg.batch_pairs, n_pairs), replace=False)
        batch = torch.stack([T[starts], T[starts + 1]], 1)
        L = losses(net, batch, N, M, cfg, torch.stack([F0[starts], F0[starts + 1]], 1))
        opt.zero_grad()
        L["total"].backward()
        opt.step()
        if it % 10 == 0 or it == cfg.iterations - 1:
            hist.append({"step": it, **{k: float(v.detach()) for k, v in L.items()}})
    net.eval()
    return net, hist


@torch.no_grad()
def predict(net: StabilizerNet, albedo: np.ndarray, neutral: np.ndarray,
            mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Warp fields float32 (T, H, W, 2) texels and wrinkle maps float32 (T, H, W, 3) for every frame."""
    N = _to_t(neutral)[None]
    F0 = initial_flows(albedo, neutral, mask, net.cfg)
    flows, wrs = [], []
    for a, f0 in zip(albedo, F0):
        f, w = net(torch.cat([_to_t(a)[None], N, _to_t(f0)[None] / net.cfg.max_flow], 1))
        flows.append(f[0].permute(1, 2, 0).numpy())
        wrs.append(w[0].permute(1, 2, 0).numpy())
    return np.stack(flows), np.stack(wrs)


def apply(flow: np.ndarray, albedo: np.ndarray, specular: np.ndarray | None = None,
          normal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Apply one frame's warp (H, W, 2) to its albedo (H, W, 3), specular (H, W) and tangent-space
    normal (H, W, 3) maps (the warp may be at a lower resolution than the maps: it is resized and
    its texel units scaled). Normals are re-normalised."""
    def fit_flow(shape):
        h, w = shape
        if flow.shape[:2] == (h, w):
            return flow
        f = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
        return f * np.array([w / flow.shape[1], h / flow.shape[0]], np.float32)

    a = warp_np(albedo, fit_flow(albedo.shape[:2]))
    s = None if specular is None else warp_np(specular, fit_flow(specular.shape[:2]))
    n = None
    if normal is not None:
        n = warp_np(normal, fit_flow(normal.shape[:2]))
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)
    return a, s, n


def save_checkpoint(path: str | Path, net: StabilizerNet, extra: dict | None = None) -> None:
    """torch.save of the weights with the architecture args (atomic)."""
    from ...core.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save({"format": "diffcap.stabilizer/1", "config": asdict(net.cfg), "state": net.state_dict(),
                    **(extra or {})}, tmp)


ARCH_KEYS = ("base_channels", "levels", "flow_stride", "wrinkle_stride", "max_flow", "init_flow")


def load_checkpoint(path: str | Path, cfg: StabilizeConfig | None = None) -> StabilizerNet:
    """Load a checkpoint; a ``cfg`` whose architecture differs from the stored one raises InputError."""
    from ...core.checkpoint import load_checkpoint as load_safe

    path = Path(path)
    ck = load_safe(path, "cpu", "stabilizer checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != "diffcap.stabilizer/1":
        raise InputError(f"{path}: not a diffcap stabilizer checkpoint")
    stored = StabilizeConfig(**ck["config"])
    if cfg is not None:
        diff = [k for k in ARCH_KEYS if getattr(cfg, k) != getattr(stored, k)]
        if diff:
            raise InputError(f"{path}: checkpoint architecture differs from the config in {', '.join(diff)}")
    net = StabilizerNet(stored)
    net.load_state_dict(ck["state"])
    net.eval()
    return net
