"""What the stage-3 PBR render loss costs per training step, on a real training set.

    .venv/bin/python benchmarks/bench_render_loss.py SET [--preset default] [--steps 10]
        [--set key=value ...] [--scratch DIR]

One process, one trainer on ``SET`` at the preset's sizes, put at the start of stage 3; then
``--steps`` whole stage-3 optimiser steps (all stage-3 terms, backward, Adam) with the render term
off, and as many with it on every step (``render.every`` ignored; the preset's ``render.*``
size, spp, views, vertex_grad), after one warm-up step each (the first render step loads the
scene). Prints, per mode, the median wall and CPU seconds per step (CPU: the process's threads,
Dr.Jit's included) and the ratio on / off, and the preset's average cost with its ``every``.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("set")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--scratch", default=None)
    a = ap.parse_args(argv)

    from diffcap.asset import losses as L
    from diffcap.asset.train import Trainer, _bounds, load_config
    from diffcap.core import mitsuba_env

    mitsuba_env.init("rgb")
    cfg = load_config(a.preset, a.overrides)
    weight = cfg.loss.render if cfg.loss.render > 0 else 0.05
    cfg = replace(cfg, loss=replace(cfg.loss, render=weight), render=replace(cfg.render, every=1))
    out = Path(a.scratch or tempfile.mkdtemp(prefix="bench_render_loss_"))
    tr = Trainer(cfg, a.set, out / "run")
    tr.step = _bounds(cfg.schedule)[1]
    tr._enter_stage(3)
    B = cfg.optim.batch_size

    def step(render: bool) -> tuple[float, float]:
        w0, c0 = time.perf_counter(), time.process_time()
        tr.cfg = replace(cfg, loss=replace(cfg.loss, render=weight if render else 0.0))
        terms = tr._stage3(B)
        total = L.weighted_total(terms, tr.cfg.loss)
        tr.opt.zero_grad(set_to_none=True)
        total.backward()
        tr.opt.step()
        return time.perf_counter() - w0, time.process_time() - c0

    res = {}
    for mode in (False, True):
        step(mode)  # warm-up
        ts = [step(mode) for _ in range(a.steps)]
        res[mode] = (statistics.median(t[0] for t in ts), statistics.median(t[1] for t in ts))
        print(f"render {'on ' if mode else 'off'} preset={a.preset} batch={B} size={cfg.render.size} spp={cfg.render.spp} "
              f"views={cfg.render.views} vertex_grad={cfg.render.vertex_grad}: {res[mode][0]:.3f} s wall, "
              f"{res[mode][1]:.3f} s CPU per stage-3 step (median of {a.steps})")
    every = load_config(a.preset, a.overrides).render.every
    for k, name in ((0, "wall"), (1, "CPU")):
        off, on = res[False][k], res[True][k]
        print(f"{name}: on / off = {on / off:.2f}x per step; with the preset's every={every}: "
              f"{(off + (on - off) / every) / off:.2f}x per stage-3 step on average")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
