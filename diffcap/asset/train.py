"""Staged training of the asset (Sec. 5.5), readable top to bottom.

Stage 1: the three VAEs, each on its own losses (their parameters are disjoint, so one Adam over
all three is the same as three separate runs). Stage 2: VAEs frozen, M_e on L_map. Stage 3:
geometry, texture and M_e fine-tuned jointly on L_G + L_T + L_map + end-to-end reconstruction
from the mapped latents (+ the optional differentiable-render loss); with
``schedule.stage3_expression`` (default) the expression VAE is fine-tuned too, on its own losses
and through L_map and the end-to-end term from jittered crops (the paper locks it; see
train/README.md).

One global step counter runs through the stages. Every ``eval_interval`` steps (and at each
stage end) the metrics of the *validation* split are computed (:mod:`diffcap.asset.splits`),
``last.pt`` is written (model args, weights, optimizer, RNG states: resume is bit-for-bit) and
``best.pt`` when the validation score (:func:`selection_score`) improves. When the schedule is
done, ``best.pt`` is evaluated once on the *test* split and ``metrics.json`` is written
(``best_step``, ``val``, ``test``, ``split``); nothing else reads the test frames. A non-finite loss stops the run with :class:`TrainingDiverged`; the last
good checkpoint stays. Run-folder outputs: ``metrics.csv`` (loss terms, samples/s), ``eval.csv``
(held-out metrics), ``losses.png``, ``eval.png``, ``previews/step_XXXXXX.png``.
"""
from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ..core.config import from_dict, to_dict
from ..core.errors import ConfigError, DiffcapError, InputError
from ..core.runfolder import RunFolder, progress
from ..dataset.layout import TrainingSet
from . import distributed as ddp
from . import losses as L
from .data import AssetData, GeometryNorm
from .geometry import augment, random_rigid
from .model import FacialAsset, ModelConfig, evaluated_state, model_args

STAGES = ("1", "2", "3", "all")


class TrainingDiverged(DiffcapError):
    """A loss became NaN/Inf; the message names the term, the step and the checkpoint kept."""


@dataclass(frozen=True)
class ScheduleConfig:
    """Steps per stage and bookkeeping intervals."""

    stage1_steps: int = 2000
    """Steps of stage 1 (the three VAEs)."""
    stage2_steps: int = 500
    """Steps of stage 2 (M_e alone)."""
    stage3_steps: int = 500
    """Steps of stage 3 (joint fine-tuning)."""
    eval_interval: int = 250
    """Steps between held-out evaluations and checkpoints."""
    stage3_expression: bool = True
    """Stage 3 also fine-tunes the expression VAE: E_e is trained through the end-to-end and
    mapping terms from (jittered) crops, alongside its own VAE losses (Eqs. 6-10). The paper
    locks it; see train/README.md for why we do not (False = the paper's schedule)."""
    log_interval: int = 10
    """Steps between rows of metrics.csv."""


@dataclass(frozen=True)
class OptimConfig:
    """Adam settings and batch."""

    batch_size: int = 8
    """Triplets (or frames) per step."""
    lr: float = 2e-4
    """Learning rate of stage 1 and 2."""
    lr_finetune: float = 5e-5
    """Learning rate of stage 3."""
    grad_clip: float = 1.0
    """Global gradient-norm clip (0 = off)."""
    e2e_batch_size: int = field(default=0, metadata={"absent": 0})
    """Stage 3: crops per step on the end-to-end path (crop -> E_e -> M_e -> D_g, D_t, with the
    mapping terms), the path that supervises geometry from images; 0 = ``batch_size``. Larger, the
    frames beyond the batch's are drawn afresh; the VAE terms keep ``batch_size`` (train/README.md,
    section "A larger end-to-end batch")."""
    ema_decay: float = field(default=0.0, metadata={"absent": 0.0})
    """Validation, ``best.pt`` and the test block use an exponential moving average of the weights
    with this decay per step (0 = off: the weights as trained). Training itself is unchanged:
    the average only decides what is evaluated and kept (train/README.md, section Weight
    averaging)."""

    def __post_init__(self):
        if not (isinstance(self.ema_decay, (int, float)) and 0.0 <= self.ema_decay < 1.0):
            raise ConfigError(f"optim.ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if not (isinstance(self.e2e_batch_size, int) and not isinstance(self.e2e_batch_size, bool)
                and (self.e2e_batch_size == 0 or self.e2e_batch_size >= self.batch_size)):
            raise ConfigError(f"optim.e2e_batch_size must be 0 (= batch_size) or an integer >= batch_size "
                              f"({self.batch_size}), got {self.e2e_batch_size!r}")


@dataclass(frozen=True)
class AugmentConfig:
    """Geometry triplets (Sec. 5.2)."""

    max_deg: float = 10.0
    """Largest random rotation angle of an augmentation, degrees."""
    max_trans: float = 0.1
    """Largest random translation per axis, normalised geometry units."""
    window: int = 2
    """Frames s are drawn within +-window of t in the same segment."""
    crop_shift_px: int = 2
    """Stage 3 with ``schedule.stage3_expression``: largest random shift of the crops E_e maps, pixels."""
    crop_brightness: float = 0.1
    """Same: largest relative brightness change of those crops."""
    crop_dropout: float = field(default=0.0, metadata={"absent": 0.0})
    """Same: dropout rate on E_e's features (before its Gaussian head) when it encodes those crops,
    as Laine et al.'s regressor has before its dense layer (0 = off; evaluation never drops)."""

    def __post_init__(self):
        if not (isinstance(self.crop_dropout, (int, float)) and 0.0 <= self.crop_dropout < 1.0):
            raise ConfigError(f"augment.crop_dropout must be in [0, 1), got {self.crop_dropout!r}")


@dataclass(frozen=True)
class RenderLossConfig:
    """Stage-3 differentiable-render loss (weight in ``loss.render``)."""

    every: int = 1
    """Add the render term every N stage-3 steps."""
    size: int = 48
    """Rendered image side (the crop is downsampled to it)."""
    spp: int = 8
    """Samples per pixel (primal and adjoint)."""
    views: int = 1
    """Crops (random views of the batch's first frame) rendered per step."""
    vertex_grad: bool = True
    """Also send gradients to the vertices (projective integrator, slower)."""


@dataclass(frozen=True)
class DataConfig:
    """How frames reach the trainer (``diffcap.asset.data``)."""

    stream: bool = False
    """Memory-map the resampled frames from ``OUT/cache/`` instead of holding them in memory
    (sets of thousands of frames)."""
    workers: int = 0
    """DataLoader worker processes that read and resample the frames (0 = in the trainer)."""


@dataclass(frozen=True)
class TrainConfig:
    """A training preset (``train/*.toml``)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    """Architecture (saved in checkpoints as the model args)."""
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    """Steps per stage, eval / log intervals."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimiser and batch."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Geometry augmentation and triplet window."""
    loss: L.LossWeights = field(default_factory=L.LossWeights)
    """Loss weights."""
    render: RenderLossConfig = field(default_factory=RenderLossConfig)
    """Render-loss settings (active when loss.render > 0)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Frame loading (in memory or memory-mapped, reader workers)."""
    seed: int = 0
    """Seed of weights, triplet sampling and VAE noise."""
    threads: int = 0
    """torch CPU threads (0 = leave torch's default)."""
    device: str = "auto"
    """``cpu``, ``cuda`` or ``auto`` (cuda when available)."""
    debug_nan_step: int = -1
    """Make the loss NaN at this step (tests the divergence guard; -1 = never)."""

    def __post_init__(self):
        if self.augment.crop_dropout > 0 and not self.schedule.stage3_expression:
            raise ConfigError("augment.crop_dropout drops E_e's features on the stage-3 crops, which "
                              "schedule.stage3_expression = false never encodes; set one of them")


def load_config(preset: str, overrides: list[str] = ()) -> TrainConfig:
    """Preset name/path (+ ``key=value`` overrides) -> TrainConfig."""
    from ..core.config import resolve_preset

    return from_dict(TrainConfig, resolve_preset(preset, "train", overrides), "train")


# ---------------------------------------------------------------------------------------------
def _bounds(s: ScheduleConfig) -> tuple[int, int, int]:
    b1 = s.stage1_steps
    return b1, b1 + s.stage2_steps, b1 + s.stage2_steps + s.stage3_steps


def stage_of(step: int, s: ScheduleConfig) -> int:
    b1, b2, _ = _bounds(s)
    return 1 if step < b1 else 2 if step < b2 else 3


def _stage_params(model: FacialAsset, stage: int) -> list[list[torch.nn.Parameter]]:
    """Trainable parameters of a stage, one group per network (everything else frozen)."""
    nets = {1: (model.expr, model.geom, model.tex), 2: (model.map,), 3: (model.geom, model.tex, model.map),
            "3e": (model.geom, model.tex, model.map, model.expr)}[stage]
    for p in model.parameters():
        p.requires_grad_(False)
    groups = []
    for n in nets:
        ps = list(n.parameters())
        for p in ps:
            p.requires_grad_(True)
        groups.append(ps)
    return groups


@torch.no_grad()
def _latent_tables(model: FacialAsset, data: AssetData, dev) -> dict[str, torch.Tensor]:
    """Means of Z_e per (frame, view), Z_g / Z_p / Z_tex per frame (unaugmented), for all frames."""
    n, v = data.images.shape[:2]
    ze = torch.cat([model.expr.encode(data.images[k].to(dev))["exp"][0][None] for k in range(n)])
    eg = [model.geom.encode(data.geometry[k:k + 1].to(dev)) for k in range(n)]
    zt = torch.cat([model.tex.encode(data.textures[k:k + 1].to(dev))["tex"][0] for k in range(n)])
    return {"ze": ze, "zg": torch.cat([e["geo"][0] for e in eg]), "zp": torch.cat([e["pose"][0] for e in eg]), "zt": zt}


class Trainer:
    """State of one training run (model, data, optimiser, RNGs); :meth:`run` is the loop."""

    def __init__(self, cfg: TrainConfig, data_dir: str | os.PathLike, out: str | os.PathLike, resume: bool = False):
        self.cfg = cfg
        self.out = Path(out)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.dev = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available() else
                                ("cpu" if cfg.device == "auto" else cfg.device))
        self.ranks, self.dev = ddp.setup(self.dev)  # torchrun: rank 0 alone writes the run folder
        ddp.local_batch(cfg.optim.batch_size, self.ranks)  # a global batch that does not split: refused now
        ddp.local_batch(cfg.optim.e2e_batch_size, self.ranks, "optim.e2e_batch_size")  # stage 3's, too
        self.ts = TrainingSet.open(data_dir)
        if cfg.loss.render > 0:  # refuse a set without its crops' lights before anything is written
            from ..core import mitsuba_env
            from .render_loss import crop_lights

            crop_lights(self.ts)
            # the render loss renders with Mitsuba: its RGB variant on the torch device's backend
            # (its Dr.Jit thread count is set by run(): see there)
            mitsuba_env.init("rgb", backend="cuda" if self.dev.type == "cuda" else "llvm")
        # the run folder first: --out is checked before anything (the streaming cache) is written into it
        self.run_folder = RunFolder(self.out, "asset.train", cfg, cfg.seed, resumable=True,
                                    inputs={"training_set_index": self.ts.root / "index.json"},
                                    extra={"data": str(self.ts.root), "device": str(self.dev),
                                           "processes": self.ranks.world}) if self.ranks.is_main else None
        ck = None
        if resume:
            from ..core.checkpoint import load_checkpoint

            p = self.out / "last.pt"
            if not p.is_file():
                raise InputError(f"{p}: no checkpoint to resume from")
            ck = load_checkpoint(p, "cpu", "training checkpoint")
            check_model_args(ck["model_args"], model_args(cfg.model), p)
        m = cfg.model
        norm = GeometryNorm(**ck["norm"]) if ck else None
        with ddp.main_first(self.ranks):  # the other ranks read the streaming cache rank 0 wrote
            self.data = AssetData(self.ts, m.image_size, m.geometry_size, m.texture_size, norm=norm,
                                  image_scale=ck["image_scale"] if ck else None,
                                  cache=self.out / "cache" if cfg.data.stream else None, workers=cfg.data.workers)
        torch.manual_seed(cfg.seed)
        self.model = FacialAsset(m, self.data.neutral).to(self.dev)
        if ck is None:  # data statistics the residual decoders are built on (restored on resume)
            d = self.data
            tmpl = d.train_mean("geometry")
            chunks = [d.train_idx[a:a + 32] for a in range(0, len(d.train_idx), 32)]
            sq = sum(float(((d.geometry[c] - tmpl) ** 2 * d.geometry_mask[c]).sum()) for c in chunks)
            dev_g = math.sqrt(sq / (sum(float(d.geometry_mask[c].sum()) for c in chunks) * 3))
            self.model.geom.template.copy_(tmpl)
            self.model.geom.offset_scale.fill_(max(dev_g, 1e-4))
            base = self.model.tex.neutral.cpu()  # the neutral, or its flat mean without wrinkle maps
            sq_t = sum(float((d.textures[c] - base).pow(2).sum()) for c in chunks)
            dev_t = math.sqrt(sq_t / (len(d.train_idx) * d.neutral.numel()))
            self.model.tex.wrinkle_scale.fill_(max(dev_t, 1e-4))
            mean_i = d.train_mean("images").mean(1)  # (1, 3, S, S): over frames and views
            sq_i = sum(float((d.images[c] - mean_i[:, None]).pow(2).sum()) for c in chunks)
            self.model.expr.set_input_statistics(mean_i, math.sqrt(sq_i / (len(d.train_idx) * d.images[0].numel())))
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.step, self.best, self.best_metrics = 0, math.inf, None
        self.opt, self.opt_stage, self.tables = None, None, None
        self._opt_state = None
        self.ema = None
        if ck:
            self.model.load_state_dict(ck["model"])
            self.step, self.best, self.best_metrics = ck["step"], ck["best"], ck.get("best_metrics")
            self.gen.set_state(ck["gen"])
            ddp.set_rng_state(ck["rng"], self.dev)
            self._opt_state = (ck["opt_stage"], ck["optimizer"])
        if cfg.optim.ema_decay > 0:
            from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

            # parameters only: the buffers (template, statistics, canonical pose) are the live model's
            self.ema = AveragedModel(self.model, multi_avg_fn=get_ema_multi_avg_fn(cfg.optim.ema_decay))
            if ck and ck.get("ema") is not None:  # a checkpoint written without the average starts it here
                self.ema.load_state_dict(ck["ema"])
        ddp.seed_rank(cfg.seed, self.ranks, self.dev, ck.get("rng_ranks") if ck else None)
        self.render_loss = None

    # -- one step per stage --------------------------------------------------------------------
    def _geometry_batch(self, t, s):
        c, d, B = self.cfg.augment, self.data, len(t)
        Ra, ta = random_rigid(B, c.max_deg, c.max_trans, self.gen)
        Rb, tb = random_rigid(B, c.max_deg, c.max_trans, self.gen)
        t, s, Ra, ta, Rb, tb = ddp.shard(self.ranks, t, s, Ra, ta, Rb, tb)  # this rank's slice of the batch
        Gt, Gs, Mt, Ms = (x.to(self.dev) for x in (d.geometry[t], d.geometry[s], d.geometry_mask[t], d.geometry_mask[s]))
        Ra, ta, Rb, tb = (x.to(self.dev) for x in (Ra, ta, Rb, tb))
        return augment(Gt, Mt, Ra, ta), augment(Gt, Mt, Rb, tb), augment(Gs, Ms, Ra, ta), Mt, Ms

    def _stage1(self, B):
        d = self.data
        I = [x.to(self.dev) for x in ddp.shard(self.ranks, *d.expression_triplet(B, self.gen))]
        terms = L.expression_terms(self.model.expr, *I)
        t, s = d.geometry_pair(B, self.cfg.augment.window, self.gen)
        terms |= L.geometry_terms(self.model.geom, *self._geometry_batch(t, s))
        f = ddp.shard(self.ranks, d.frames_batch(B, self.gen))
        terms |= L.texture_terms(self.model.tex, d.textures[f].to(self.dev), sq=self.cfg.loss.tex_sq)
        return terms

    def _stage2(self, B):
        f = self.data.frames_batch(B, self.gen)
        v = torch.randint(len(self.data.views), (B,), generator=self.gen)
        f, v = ddp.shard(self.ranks, f, v)
        tb = self.tables
        return L.mapping_terms(self.model.map, tb["ze"][f, v], tb["zg"][f], tb["zt"][f])

    def _stage3(self, B):
        d, mdl = self.data, self.model
        t, s = d.geometry_pair(B, self.cfg.augment.window, self.gen)
        terms = L.geometry_terms(mdl.geom, *self._geometry_batch(t, s))
        terms |= L.texture_terms(mdl.tex, d.textures[t].to(self.dev), sq=self.cfg.loss.tex_sq)
        v = torch.randint(len(d.views), (B,), generator=self.gen)
        extra = self.cfg.optim.e2e_batch_size - B
        if extra > 0:  # more crops on the end-to-end path than the VAE terms take
            t = torch.cat([t, d.frames_batch(extra, self.gen)])
            v = torch.cat([v, torch.randint(len(d.views), (extra,), generator=self.gen)])
        if self.cfg.schedule.stage3_expression:  # E_e learns from the end-to-end loss, stays a VAE
            I = [x.to(self.dev) for x in ddp.shard(self.ranks, *d.expression_triplet(B, self.gen))]
            terms |= L.expression_terms(mdl.expr, *I)
            a = self.cfg.augment  # jittered over the global batch, then sliced
            crops = jitter_crops(d.images[t, v], a.crop_shift_px, a.crop_brightness, self.gen)
            t, v, crops = ddp.shard(self.ranks, t, v, crops)
            ze = mdl.expr.encode(crops.to(self.dev), dropout=a.crop_dropout)["exp"][0]
        else:
            t, v = ddp.shard(self.ranks, t, v)
            ze = self.tables["ze"][t, v]
        Gt, Mt, Tt = d.geometry[t].to(self.dev), d.geometry_mask[t].to(self.dev), d.textures[t].to(self.dev)
        eg = mdl.geom.encode(Gt)
        zt = mdl.tex.encode(Tt)["tex"][0]
        terms |= L.mapping_terms(mdl.map, ze, eg["geo"][0], zt)
        pg, pt = mdl.map(ze)
        G_hat = mdl.geom.decode(pg)  # the inference path of Eq. 19: canonical pose (fixed in stage 3)
        T_hat = mdl.tex.decode(pt)
        terms["e2e.e2e"] = L.l2(G_hat, Gt, Mt) / mdl.geom.offset_scale
        terms["e2e.e2e_tex"] = L.texture_error(T_hat, Tt, mdl.tex.wrinkle_scale, self.cfg.loss.tex_sq)
        if self.cfg.loss.render > 0 and (self.step % self.cfg.render.every == 0):
            terms["render.render"] = self._render_term(t, v, pg, pt)
        return terms

    def _render_term(self, t, v, pg, pt):
        from .render_loss import RenderLoss

        if self.render_loss is None:
            self.render_loss = RenderLoss(self.ts, self.data, self.cfg.render)
        mdl = self.model
        zp = self.tables["zp"][t[:1]]
        G = mdl.geom.decode(pg[:1], zp)
        T = mdl.tex.decode(pt[:1])
        return self.render_loss(G[0], T[0], int(t[0]), self.gen)

    # -- the loop ------------------------------------------------------------------------------
    def _enter_stage(self, stage: int):
        params = _stage_params(self.model, "3e" if stage == 3 and self.cfg.schedule.stage3_expression else stage)
        lr = self.cfg.optim.lr_finetune if stage == 3 else self.cfg.optim.lr
        self.opt = torch.optim.Adam([{"params": g} for g in params], lr=lr)
        self._fresh_stage = True
        if self._opt_state is not None and self._opt_state[0] == stage:
            self.opt.load_state_dict(self._opt_state[1])
            self._fresh_stage = False
        self._opt_state = None
        self.opt_stage = stage
        self._step = ddp.stage_step(self.model, {1: self._stage1, 2: self._stage2, 3: self._stage3}[stage],
                                    self.ranks, self.dev)
        self.tables = _latent_tables(self.model, self.data, self.dev) if stage >= 2 else None
        if stage == 3 and self._fresh_stage:
            self.model.geom.canonical_pose.copy_(self.tables["zp"][self.data.train_idx].mean(0))
        if stage == 2 and self._fresh_stage:
            tr, tb = self.data.train_idx, self.tables
            self.model.map.set_statistics(tb["ze"][tr].flatten(0, 1), tb["zg"][tr].repeat_interleave(tb["ze"].shape[1], 0),
                                          tb["zt"][tr].repeat_interleave(tb["ze"].shape[1], 0))
        self.model.train()

    def run(self, stage: str = "all", stop_at: int | None = None) -> dict:
        """Train up to the end of ``stage`` (``"1"``, ``"2"``, ``"3"`` or ``"all"``) or ``stop_at``.
        Returns the last held-out metrics.

        With the render loss on and ``threads`` set, Dr.Jit runs on ``threads`` threads meanwhile
        (and gets its count back after): the render term's adjoint sums gradients with atomic adds
        whose order follows the thread schedule, so with ``threads = 1`` a run and a resume are bit
        for bit whatever the load (train/README.md, Render loss)."""
        if self.cfg.loss.render <= 0:
            return self._run(stage, stop_at)
        from ..core import mitsuba_env

        with mitsuba_env.drjit_threads(self.cfg.threads):
            return self._run(stage, stop_at)

    def _run(self, stage: str, stop_at: int | None) -> dict:
        if stage not in STAGES:
            raise ConfigError(f"--stage must be one of {', '.join(STAGES)}, got {stage!r}")
        sch = self.cfg.schedule
        b = _bounds(sch)
        target = b[2] if stage == "all" else b[int(stage) - 1]
        start_of = {"1": 0, "2": b[0], "3": b[1], "all": 0}[stage]
        if self.step < start_of:
            raise ConfigError(f"stage {stage} starts at step {start_of} but the run is at step {self.step}; "
                              f"train the earlier stage(s) first (--stage {int(stage) - 1}, then --resume)")
        if stop_at is not None:
            target = min(target, stop_at)
        log = _CsvLog if self.ranks.is_main else ddp.NullLog
        logf = log(self.out / "metrics.csv", ["step", "stage", "loss", *ALL_TERMS, "samples_per_s"], self.step)
        evalf = log(self.out / "eval.csv", ["step", "stage", *EVAL_KEYS], self.step)
        metrics = {}
        bar = progress(total=target - self.step, desc="train")
        t0, n0 = time.perf_counter(), 0
        while self.step < target:
            st = stage_of(self.step, sch)
            if st != self.opt_stage:
                self._enter_stage(st)
            B = self.cfg.optim.batch_size
            terms = self._step(B)
            total = L.weighted_total(terms, self.cfg.loss)
            if self.step == self.cfg.debug_nan_step:
                total = total * float("nan")
            total_all = ddp.mean_over_ranks(total, self.ranks)  # the global batch's loss
            if not torch.isfinite(total_all):
                bad = [k for k, v in terms.items() if not torch.isfinite(v)] or ["total"]
                msg = (f"loss {', '.join(bad)} became non-finite at step {self.step} (stage {st}); stopped; "
                       f"last good checkpoint kept: {self.out / 'last.pt'}")
                if self.ranks.is_main:
                    (self.out / "diverged.txt").write_text(msg + "\n")
                bar.close()
                raise TrainingDiverged(msg)
            self.opt.zero_grad(set_to_none=True)
            total.backward()
            if self.cfg.optim.grad_clip > 0:  # per network, so one VAE's gradients never scale another's
                for g in self.opt.param_groups:
                    torch.nn.utils.clip_grad_norm_(g["params"], self.cfg.optim.grad_clip)
            self.opt.step()
            if self.ema is not None:
                self.ema.update_parameters(self.model)
            self.step += 1
            n0 += B
            bar.update(1)
            if self.step % sch.log_interval == 0 or self.step == target:
                dt = time.perf_counter() - t0
                row = {"step": self.step, "stage": st, "loss": total_all.item(), "samples_per_s": n0 / max(dt, 1e-9)}
                row |= {k: ddp.mean_over_ranks(v, self.ranks).item() for k, v in terms.items()}
                logf.write(row)
                t0, n0 = time.perf_counter(), 0
                bar.set_postfix(stage=st, loss=f"{total_all.item():.4f}")
            stage_end = self.step in b
            if self.step % sch.eval_interval == 0 or stage_end or self.step == target:
                metrics = self.evaluate()
                evalf.write({"step": self.step, "stage": st, **metrics})
                score = selection_score(metrics) if st >= 2 and self.data.val_idx else math.inf
                if score < self.best:
                    self.best, self.best_metrics = score, metrics
                    self.save("best.pt", weights=self._evaluated())
                self.save("last.pt")
                self.model.train()
        bar.close()
        logf.close()
        evalf.close()
        if not metrics:
            metrics = self.evaluate()
        from .report import plot_run

        if self.ranks.is_main:
            plot_run(self.out)
        result = {"val": metrics}
        if self.step >= b[2] and not self.data.val_idx:
            self.save("best.pt", weights=self._evaluated())  # no val split: no selection, the final model
        if self.step >= b[2] and self.ranks.is_main:
            result = self.final_test()
        if self.run_folder is not None:
            cache = [f"cache/{p.name}" for p in (self.out / "cache").glob("*")]
            self.run_folder.finish(exclude=("manifest.json", "last.pt", "best.pt", *cache))
        return result

    def final_test(self) -> dict:
        """Evaluate ``best.pt`` (``last.pt`` when no checkpoint was ever scored: its averaged weights
        when ``optim.ema_decay`` is on) on the test split once and write ``metrics.json``; a finished
        run's existing metrics.json is returned as is."""
        import json

        from ..core.atomic import write_text
        from .report import evaluate

        p = self.out / "metrics.json"
        if p.is_file():
            return json.loads(p.read_text())
        name = "best.pt" if (self.out / "best.pt").is_file() else "last.pt"
        from ..core.checkpoint import load_checkpoint

        ck = load_checkpoint(self.out / name, "cpu", "training checkpoint")
        model = FacialAsset(self.cfg.model, self.data.neutral).to(self.dev)
        model.load_state_dict(evaluated_state(ck, model))
        model.eval()
        if not self.data.test_idx:
            raise InputError(f"training set {self.ts.root}: no test segment to report")
        result = {"checkpoint": name, "best_step": ck["step"], "val": ck.get("best_metrics") or {},
                  "test": evaluate(model, self.data, self.dev, "test"), "split": self.data.split.to_json(self.ts)}
        write_text(p, json.dumps(result, indent=1))
        return result

    # -- evaluation and checkpoints ------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        """Metrics on the validation split (the train split for a set too small to have one, where
        nothing is selected; see :func:`diffcap.asset.report.evaluate`)."""
        from .report import evaluate, save_previews

        self.model.eval()
        if stage_of(self.step - 1, self.cfg.schedule) < 3:  # fixed during stage 3 (its e2e term uses it)
            tables = _latent_tables(self.model, self.data, self.dev)
            self.model.geom.canonical_pose.copy_(tables["zp"][self.data.train_idx].mean(0))
        model = self._evaluated()
        model.eval()
        m = evaluate(model, self.data, self.dev, "val" if self.data.val_idx else "train")
        if self.ranks.is_main:
            save_previews(model, self.data, self.dev, self.out / "previews" / f"step_{self.step:06d}.png",
                          step=self.step)
        return m

    def _evaluated(self) -> FacialAsset:
        """The weights evaluated and kept: the moving average (with the live model's buffers) when
        ``optim.ema_decay`` is on, else the model itself."""
        if self.ema is None:
            return self.model
        with torch.no_grad():
            for a, b in zip(self.ema.module.buffers(), self.model.buffers()):
                a.copy_(b)
        return self.ema.module

    def save(self, name: str, weights: torch.nn.Module | None = None) -> Path:
        """Write a checkpoint: the live weights (or ``weights``: best.pt's evaluated ones) and the
        training state; with weight averaging on, the average too (``ema``)."""
        from ..core.atomic import atomic_path

        ck = {"model_args": model_args(self.cfg.model), "model": (self.model if weights is None else weights).state_dict(), "step": self.step,
              "best": self.best, "best_metrics": self.best_metrics, "gen": self.gen.get_state(), "rng": ddp.rng_state(self.dev),
              "opt_stage": self.opt_stage, "optimizer": self.opt.state_dict() if self.opt else None,
              "norm": asdict(self.data.norm), "image_scale": self.data.image_scale, "views": self.data.views,
              "config": to_dict(self.cfg), "neutral_full": self.data.neutral_full.half(),
              "neutral_roughness": torch.tensor(self.ts.neutral_maps().roughness, dtype=torch.float32).half(),
              "template": _template(self.ts), "geometry_uv_box": list(self.ts.geometry_uv_box),
              "geometry_mask": (self.data.train_mean("geometry_mask")[0, 0] > 0.5).float()}
        if self.ema is not None:
            ck["ema"] = self.ema.state_dict()
        if self.ranks.active:  # every rank's noise stream (collective: all ranks save in step)
            ck["rng_ranks"] = ddp.rng_states(self.ranks, self.dev)
        p = self.out / name
        if not self.ranks.is_main:
            return p
        with atomic_path(p) as tmp:
            torch.save(ck, tmp)
        return p


def jitter_crops(img: torch.Tensor, shift_px: int, brightness: float, gen: torch.Generator) -> torch.Tensor:
    """Crops (B, 3, S, S) shifted by one random whole-pixel offset in [-shift_px, shift_px]^2
    (wrapping) and each scaled by a random factor in [1 - brightness, 1 + brightness]."""
    if shift_px:
        dy, dx = (int(x) for x in torch.randint(-shift_px, shift_px + 1, (2,), generator=gen))
        img = torch.roll(img, shifts=(dy, dx), dims=(2, 3))
    if brightness:
        img = img * (1 + brightness * (2 * torch.rand(img.shape[0], 1, 1, 1, generator=gen) - 1))
    return img


def _template(ts: TrainingSet) -> dict:
    m = ts.template_mesh()
    return {k: torch.tensor(v) for k, v in  # tensors: loadable with weights_only
            (("positions", m.positions), ("faces", m.faces), ("uv", m.uv), ("face_uv", m.face_uv))}


def check_model_args(saved: dict, wanted: dict, where) -> None:
    """Refuse a checkpoint whose architecture differs; names the first differing key. A key the
    checkpoint lacks is filled only where its field declares what its absence means
    (:func:`~diffcap.core.config.fill_absent`)."""
    from ..core.config import fill_absent

    saved = fill_absent(ModelConfig, saved)
    if saved != wanted:
        diff = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
        k = diff[0]
        raise ConfigError(f"{where}: checkpoint architecture differs from the preset at model.{k} "
                          f"(checkpoint {saved.get(k)!r}, preset {wanted.get(k)!r}); refusing to resume")


ALL_TERMS = [f"{n}.{t}" for n, ts in (("expr", ("rec", "cyc", "exp", "view", "cro", "kl")),
                                      ("geom", ("rec", "cyc", "geo", "pos", "cro", "kl")),
                                      ("tex", ("rec", "cyc", "kl")), ("map", ("map",)), ("e2e", ("e2e", "e2e_tex")),
                                      ("render", ("render",))) for t in ts]
EVAL_KEYS = ["geo_rmse_vae", "geo_rmse_infer", "geo_rmse_mean_shape", "geo_rmse_infer_mm", "tex_l1_vae",
             "tex_l1_infer", "tex_l1_neutral", "tex_l1_vae_wrinkle", "tex_l1_infer_wrinkle", "tex_l1_neutral_wrinkle",
             "expr_l1"]


def selection_score(m: dict[str, float]) -> float:
    """Validation score best.pt minimises: inference geometry RMSE over the mean shape's plus
    inference texture L1 over the neutral's (each 1.0 for a model no better than its baseline)."""
    return m["geo_rmse_infer"] / max(m["geo_rmse_mean_shape"], 1e-12) + m["tex_l1_infer"] / max(m["tex_l1_neutral"], 1e-12)


class _CsvLog:
    """Append rows to a CSV; on resume, rows after ``from_step`` (an interrupted tail) are dropped."""

    def __init__(self, path: Path, cols: list[str], from_step: int):
        self.cols = cols
        rows = []
        if path.is_file() and from_step > 0:
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= from_step]
        self.f = open(path, "w", newline="")
        self.w = csv.DictWriter(self.f, fieldnames=cols, extrasaction="ignore")
        self.w.writeheader()
        for r in rows:
            self.w.writerow(r)
        self.f.flush()

    def write(self, row: dict):
        self.w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
        self.f.flush()

    def close(self):
        self.f.close()


def extend_run(cfg: TrainConfig, out: str | os.PathLike, data_dir: str | os.PathLike) -> None:
    """Make the training run in ``out`` (finished or stopped) a run of ``cfg``, whose only
    difference from the run's config may be a longer stage 3 (``schedule.stage3_steps``); then
    :func:`train` with ``resume=True`` continues it. Stage 3 is the last stage and the learning rate
    is constant within a stage, so the extended run makes the same steps as one run of the longer
    schedule (it also evaluated where the shorter one ended). The shorter schedule's test block,
    ``metrics.json``, is kept as ``metrics.stage3_<steps>.json``. Everything the continuation
    checks (the training set, the seed, the inputs) is checked before the folder is touched.
    Idempotent: a rerun is a no-op."""
    import tomllib

    from ..core.config import dump_toml, toml_roundtrip
    from ..core.runfolder import config_difference, stored_config

    out = Path(out)
    p = out / "config.toml"
    if not (out / "last.pt").is_file() or not p.is_file():
        raise InputError(f"--extend: {out} holds no training run to extend (no last.pt or config.toml)")
    try:
        old = stored_config(tomllib.loads(p.read_text(encoding="utf-8")), cfg)
    except (OSError, ValueError) as exc:
        raise InputError(f"--extend: {p}: unreadable ({exc})") from None
    new = toml_roundtrip(cfg)
    n_old, n_new = old.get("schedule", {}).get("stage3_steps"), cfg.schedule.stage3_steps
    if not isinstance(n_old, int) or isinstance(n_old, bool):
        raise InputError(f"--extend: {p}: no integer schedule.stage3_steps")
    if n_new < n_old:
        raise ConfigError(f"--extend makes stage 3 longer: schedule.stage3_steps {n_new} < the run's {n_old}")
    same = {**old, "schedule": {**old["schedule"], "stage3_steps": n_new}}
    if same != new:
        raise ConfigError(f"--extend: {out}: only schedule.stage3_steps may differ from the run's config; "
                          f"this differs too: {config_difference(same, new)}")
    if n_new == n_old:
        return
    import dataclasses

    from ..core.runfolder import run_difference, sha256_file

    ts = TrainingSet.open(data_dir)
    shorter = dataclasses.replace(cfg, schedule=dataclasses.replace(cfg.schedule, stage3_steps=n_old))
    what = run_difference(out, shorter, cfg.seed, {"training_set_index": {"sha256": sha256_file(ts.root / "index.json")}})
    if what:
        raise ConfigError(f"--extend: {out} holds a training run with {what}; nothing was changed")
    m = out / "metrics.json"
    if m.is_file():
        m.replace(out / f"metrics.stage3_{n_old}.json")
    dump_toml(p, cfg)


def train(cfg: TrainConfig, data_dir, out, stage: str = "all", resume: bool = False, stop_at: int | None = None) -> dict:
    """Train (or resume) a run. Returns ``{"val": last validation metrics}``, and when the
    schedule is done the contents of metrics.json (``best_step``, ``val``, ``test``, ``split``)."""
    return Trainer(cfg, data_dir, out, resume=resume).run(stage, stop_at)
