"""Cross-identity retargeting (Sec. 6.2): a driver's footage animates the trained performer.

Two phases, as the paper describes them:

1. **Fine-tune the expression network** on the extended set: the original training set's
   expression triplets (Eq. 10 losses, indicator channel 0) plus the driver's crops (their
   reconstruction L1 + KL, indicator 1). With ``discriminator`` on, an MLP on Z_e learns to tell
   driver from original through a gradient-reversal layer (Ganin and Lempitsky 2015): the
   encoder receives the negated gradient, ramped in by :func:`grl_schedule`, so Z_e is pushed to
   carry no identity. An *anchor* keeps the original crops' Z_e where the checkpoint's encoder
   put them, in M_e's standardised units: M_e reads Z_e standardised by the training frames'
   per-dimension spread, a few percent of its magnitude; without the anchor the checkpoint's M_e
   no longer read the fine-tuned Z_e (measured in docs/APPLICATIONS.md), the refinement had to
   re-learn the mapping and the driver gained nothing.
2. **Lock it and refine** M_e (stage 2) and geometry, texture and M_e (stage 3) on the original
   data, with the training run's own trainer (:class:`diffcap.asset.train.Trainer`) from the
   fine-tuned weights; the retargeted asset is ``OUT/refine/last.pt`` (the last step; no
   selection on the held-out split).

Driver crops come from :func:`diffcap.apps.footage.face_crops` (known camera or Haar), so the
driver may be filmed by another camera under other lights. :func:`vertex_rmse_mm` scores a
result where the truth is known (the original performer performing the driver's weights).
"""
from __future__ import annotations

import copy
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..asset import losses as L
from ..asset.data import AssetData, GeometryNorm
from ..asset.nets import MLP, kl_divergence, reparameterize
from ..asset.train import TrainConfig, Trainer
from ..core.config import deep_merge, from_dict, to_dict
from ..core.errors import InputError
from ..core.runfolder import RunFolder, progress
from ..dataset.layout import TrainingSet
from .footage import face_crops, read_footage
from .predict import Asset, training_set_of


@dataclass(frozen=True)
class RetargetConfig:
    """``diffcap apply retarget`` settings."""

    finetune_steps: int = 300
    """Steps of phase 1 (expression network + discriminator); 0 = no fine-tuning (phase 2 only)."""
    refine_map_steps: int = 100
    """Phase 2a: steps of M_e alone on the new Z_e (the trainer's stage 2)."""
    refine_steps: int = 200
    """Phase 2b: steps of geometry, texture and M_e (the trainer's stage 3)."""
    batch_size: int = 8
    """Original triplets and driver crops per step (each)."""
    lr: float = 2e-4
    """Adam learning rate of phase 1 (phase 2 uses the checkpoint's own)."""
    driver_rec: float = 1.0
    """Weight of the driver's reconstruction L1."""
    discriminator: bool = True
    """Add the identity discriminator on Z_e behind the gradient-reversal layer."""
    adversarial: float = 0.03
    """Scale of the reversed gradient the encoder gets from the discriminator's loss (the
    discriminator itself minimises its loss at full weight). Z_e is compared in M_e's
    standardised units, where a step of the encoder moves it far: at 0.1 and 1.0 the driver's
    Z_e ended further from the original's than before fine-tuning (docs/APPLICATIONS.md). 0.03
    with ``anchor`` 10 was chosen on bench_apps' seeds 1 and 2 (docs/APPLICATIONS.md)."""
    grl_ramp: bool = True
    """Ramp the reversed gradient from 0 to ``adversarial`` over phase 1 (:func:`grl_schedule`)."""
    anchor: float = 10.0
    """Weight of the anchor: mean square of the original crops' Z_e minus the checkpoint's Z_e,
    in M_e's standardised units, so the frame M_e was fit in is kept while the driver's Z_e moves.
    Since the encoder reads standardised crops, a weak anchor (1 or 0.1) let the driver's Z_e land
    where the checkpoint's M_e reads nonsense on some drivers (docs/APPLICATIONS.md)."""
    disc_hidden: int = 64
    """Hidden width of the discriminator MLP (two hidden layers); it sees Z_e standardised by
    the mapping MLP's training statistics (Z_e varies by a few percent of its magnitude)."""
    disc_lr: float = 1e-3
    """Adam learning rate of the discriminator."""
    max_frames: int = 0
    """Use at most this many driver frames (0 = all)."""
    smooth_window: int = 5
    """Haar crop-box smoothing window (footage without calibration)."""
    seed: int = 0
    """Seed of batches, VAE noise and the discriminator's weights."""


class _ReverseGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, scale):
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return -ctx.scale * g, None


def reverse_grad(x: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """Identity forward; gradient multiplied by ``-scale`` backward (Ganin and Lempitsky 2015)."""
    return _ReverseGrad.apply(x, scale)


class IdentityDiscriminator(nn.Module):
    """Z_e (B, De) -> logit (B,) of "driver" (1) vs "original performer" (0)."""

    def __init__(self, z_exp: int, hidden: int):
        super().__init__()
        self.mlp = MLP([z_exp, hidden, hidden, 1])

    def forward(self, ze):
        return self.mlp(ze)[:, 0]


def _training_set_of(ck: dict, checkpoint: Path, data: str | None) -> Path:
    if data:
        return Path(data)
    p = training_set_of(checkpoint)
    if p is None:
        raise InputError(f"{checkpoint}: pass --data (the original training set); "
                         f"{checkpoint.parent / 'manifest.json'} does not name it")
    return p


def grl_schedule(progress_fraction: float) -> float:
    """Ganin and Lempitsky's (2015) ramp of the reversed gradient: 0 at the start, -> 1 at the end
    (2 / (1 + exp(-10 p)) - 1), so the encoder is not pushed before the discriminator has learnt."""
    return float(2.0 / (1.0 + np.exp(-10.0 * progress_fraction)) - 1.0)


def finetune_expression(asset: Asset, data: AssetData, driver: torch.Tensor, cfg: RetargetConfig, weights: L.LossWeights,
                        log=None) -> dict[str, float]:
    """Phase 1 in place on ``asset.model.expr``. ``driver``: model-input crops (Fd, 3, S, S).
    Returns the last step's loss terms."""
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 11)
    vae = asset.model.expr
    ref = copy.deepcopy(vae).eval()  # the checkpoint's encoder: the frame M_e was fit in
    for p in list(asset.model.parameters()) + list(ref.parameters()):
        p.requires_grad_(False)
    for p in vae.parameters():
        p.requires_grad_(True)
    disc = IdentityDiscriminator(asset.model.cfg.z_exp, cfg.disc_hidden).to(asset.device)
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.lr)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.disc_lr) if cfg.discriminator else None
    zm, zs = asset.model.map.ze_mean, asset.model.map.ze_scale  # M_e's standardisation of Z_e
    bce = nn.BCEWithLogitsLoss()
    B, last = cfg.batch_size, {}
    asset.model.train()
    for step in progress(range(cfg.finetune_steps), desc="retarget: fine-tune E_e/D_e"):
        I = [x.to(asset.device) for x in data.expression_triplet(B, gen)]
        terms = L.expression_terms(vae, *I)
        Id = driver[torch.randint(len(driver), (B,), generator=gen)]
        e = vae.encode(Id)
        ze_d, zv_d = reparameterize(*e["exp"], True), reparameterize(*e["view"], True)
        terms["driver.rec"] = L.l1(vae.decode(ze_d, zv_d, torch.ones(B, device=Id.device)), Id)
        terms["driver.kl"] = kl_divergence(*e["exp"]) + kl_divergence(*e["view"])
        total = L.weighted_total({k: v for k, v in terms.items() if k.startswith("expr.")}, weights)
        total = total + cfg.driver_rec * terms["driver.rec"] + weights.kl * terms["driver.kl"]
        ze_o = vae.encode(I[0])["exp"][0]
        if cfg.anchor > 0:
            with torch.no_grad():
                ze_ref = ref.encode(I[0])["exp"][0]
            terms["anchor"] = (((ze_o - ze_ref) / zs) ** 2).mean()
            total = total + cfg.anchor * terms["anchor"]
        if cfg.discriminator:
            lam = cfg.adversarial * (grl_schedule(step / max(1, cfg.finetune_steps - 1)) if cfg.grl_ramp else 1.0)
            z = reverse_grad((torch.cat([ze_o, e["exp"][0]]) - zm) / zs, lam)
            lab = torch.cat([torch.zeros(B), torch.ones(B)]).to(z.device)
            terms["disc.bce"] = bce(disc(z), lab)
            total = total + terms["disc.bce"]
        if not torch.isfinite(total):
            raise InputError(f"retarget fine-tuning diverged at step {step} (non-finite loss)")
        opt.zero_grad(set_to_none=True)
        if opt_d is not None:
            opt_d.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(list(vae.parameters()), 1.0)
        opt.step()
        if opt_d is not None:
            opt_d.step()
        last = {k: float(v.detach()) for k, v in terms.items()}
        if log is not None:
            log(step, last)
    asset.model.eval()
    return last


def retarget(checkpoint, driver, out, cfg: RetargetConfig = RetargetConfig(), data: str | None = None,
             device: str = "cpu") -> Path:
    """Run both phases; returns the retargeted checkpoint ``OUT/refine/last.pt``."""
    out = Path(out)
    asset = Asset.load(checkpoint, device)
    ck = asset.ck
    if "config" not in ck:
        raise InputError(f"{checkpoint}: no training config in the checkpoint; cannot refine")
    data_dir = _training_set_of(ck, Path(checkpoint), data)
    fo = read_footage(driver, cfg.max_frames)
    crops, _, method = face_crops(fo, asset.model.cfg.image_size, cfg.smooth_window)
    rf = RunFolder(out, "apps.retarget", {"checkpoint": str(checkpoint), "driver": str(driver), "data": str(data_dir),
                                          **asdict(cfg)}, cfg.seed, inputs={"checkpoint": checkpoint},
                   extra={"crop_method": method, "driver_frames": int(len(crops))})
    tcfg = from_dict(TrainConfig, ck["config"], "checkpoint config")
    if tcfg.threads:
        torch.set_num_threads(tcfg.threads)
    m = tcfg.model
    ts = TrainingSet.open(data_dir)
    adata = AssetData(ts, m.image_size, m.geometry_size, m.texture_size, norm=asset.norm, image_scale=float(ck["image_scale"]))
    rows = []
    finetune_expression(asset, adata, asset.images(crops), cfg, tcfg.loss,
                        log=lambda s, t: rows.append({"step": s, **t}) if s % 10 == 0 or s == cfg.finetune_steps - 1 else None)
    _write_csv(out / "finetune.csv", rows)
    # phase 2: the trainer's stages 2 and 3 from the fine-tuned weights, expression network locked
    sch = tcfg.schedule
    over = {"schedule": {"stage2_steps": cfg.refine_map_steps, "stage3_steps": cfg.refine_steps,
                         "eval_interval": max(1, cfg.refine_map_steps + cfg.refine_steps),
                         "stage3_expression": False}, "seed": cfg.seed}  # the paper's lock (Sec. 6)
    rcfg = from_dict(TrainConfig, deep_merge(to_dict(tcfg), over), "retarget refine")
    tr = Trainer(rcfg, data_dir, out / "refine")
    tr.model.load_state_dict(asset.model.state_dict())
    tr.step = sch.stage1_steps
    tr.run("all")
    p = tr.save("last.pt")
    rf.finish()
    return p


def _write_csv(path: Path, rows: list[dict]) -> None:
    import csv

    from ..core.atomic import atomic_path

    cols = sorted({k for r in rows for k in r}, key=lambda k: (k != "step", k))
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def predict_vertices(checkpoint, crops: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Crops (F, s, s, 3) linear RGB -> head-frame vertices (F, N, 3) with an asset checkpoint."""
    a = Asset.load(checkpoint, device)
    return a.vertices(a.decode(a.encode(a.images(crops)))[0])


def vertex_rmse_mm(pred: np.ndarray, truth: np.ndarray, ids: np.ndarray | None = None) -> float:
    """RMS over frames and vertices (``ids``, default all) of the 3D distance, millimetres;
    (F, N, 3) each, metres."""
    d = np.asarray(pred, np.float64) - truth
    if ids is not None:
        d = d[:, ids]
    return float(np.sqrt((d ** 2).sum(-1).mean()) * 1000.0)
