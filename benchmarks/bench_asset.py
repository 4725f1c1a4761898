"""Throughput of the neural asset: training steps/s per VAE and inference frames/s.

    .venv/bin/python benchmarks/bench_asset.py [--presets tiny paper] [--steps 3] [--threads 1]
        [--full-res 4096] [--device cpu]

Per preset: one optimiser step of each VAE's stage-1 loss (expression triplet, geometry triplet,
texture) on random tensors of the preset's sizes and batch, timed after one warm-up step (median
of ``--steps``); inference = E_e -> M_e -> D_g, D_tex -> wrinkles upsampled onto a ``--full-res``
neutral (Eq. 19), batch 1. Prints one line per measurement.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from diffcap.asset import losses as L
from diffcap.asset.model import FacialAsset
from diffcap.asset.texture import compose_full
from diffcap.asset.train import load_config


def _time(fn, steps: int, dev) -> float:
    fn()
    ts = []
    for _ in range(steps):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def bench(preset: str, steps: int, full_res: int, dev) -> None:
    cfg = load_config(preset)
    m, B = cfg.model, cfg.optim.batch_size
    model = FacialAsset(m).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    S, G, T = m.image_size, m.geometry_size, m.texture_size
    img = [torch.rand(B, 3, S, S, device=dev) for _ in range(3)]
    geo = [torch.rand(B, 3, G, G, device=dev) * 2 - 1 for _ in range(3)]
    mask = torch.ones(B, 1, G, G, device=dev)
    tex = torch.rand(B, 7, T, T, device=dev)

    def step(terms_fn):
        def f():
            opt.zero_grad(set_to_none=True)
            sum(terms_fn().values()).backward()
            opt.step()
        return f

    for name, fn in (("expression", lambda: L.expression_terms(model.expr, *img)),
                     ("geometry", lambda: L.geometry_terms(model.geom, *geo, mask, mask)),
                     ("texture", lambda: L.texture_terms(model.tex, tex))):
        dt = _time(step(fn), steps, dev)
        print(f"{preset:6s} train {name:10s} batch {B}: {1 / dt:8.3f} steps/s  {B / dt:8.2f} samples/s", flush=True)
    neutral = torch.rand(7, full_res, full_res, device=dev)
    x = img[0][:1]

    @torch.no_grad()
    def infer():
        G_, W, _ = model.infer(x)
        return compose_full(W, neutral)

    model.eval()
    dt = _time(infer, steps, dev)
    print(f"{preset:6s} infer (crop {S} -> geometry {G}, textures {full_res}): {1 / dt:8.3f} frames/s", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--full-res", type=int, default=4096)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    print(f"torch {torch.__version__}, device {dev}, threads {torch.get_num_threads()}")
    for p in a.presets:
        bench(p, a.steps, a.full_res, dev)


if __name__ == "__main__":
    main()
