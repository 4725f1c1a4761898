"""Table 2's geometry metric on the *validation* frames of a training set, for choosing a training
recipe without reading the test split (train/README.md, section "A larger end-to-end batch").

    .venv/bin/python benchmarks/val_table2.py SET RUN [RUN ...] [--baselines DIR]

For each RUN (a `diffcap train` folder) prints the geometry RMSE of its `best.pt` from single crops
(Eq. 19, `diffcap eval`'s per-frame metric: mean over the validation frames and input views) and
its ratio to the mean shape's. With ``--baselines DIR`` it also trains (or reuses) the
`protocol_tiny` Laine 2017 and Lombardi 2018 re-implementations into DIR on the same split and
prints theirs. The test frames are not read.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from diffcap.asset.data import AssetData, GeometryNorm
from diffcap.asset.infer import load_checkpoint
from diffcap.core import mitsuba_env
from diffcap.dataset.layout import TrainingSet
from diffcap.evaluation.predict import Predictor
from diffcap.evaluation.run import frame_rmse


def _val_rmse(pred: Predictor, data: AssetData, method: str) -> float:
    return float(np.mean(frame_rmse(pred, data, method, data.val_idx)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("set", help="training set folder (or a protocol folder holding dataset/)")
    ap.add_argument("runs", nargs="+", help="diffcap train run folders (their best.pt)")
    ap.add_argument("--baselines", help="folder to train / reuse protocol_tiny's Laine and Lombardi in")
    a = ap.parse_args()
    torch.set_num_threads(1)
    mitsuba_env.init("rgb")
    root = Path(a.set) / "dataset" if (Path(a.set) / "dataset").is_dir() else Path(a.set)
    ts = TrainingSet.open(root)
    for i, run in enumerate(a.runs):
        asset, ck = load_checkpoint(Path(run) / "best.pt")
        mc = asset.cfg
        data = AssetData(ts, mc.image_size, mc.geometry_size, mc.texture_size,
                         norm=GeometryNorm(tuple(ck["norm"]["centre"]), float(ck["norm"]["scale"])),
                         image_scale=float(ck["image_scale"]))
        nets = {}
        if a.baselines and i == 0:
            from diffcap.evaluation import run as R
            from diffcap.evaluation.protocol import load_protocol

            nets = R._baselines(load_protocol("tiny"), data, Path(a.baselines))[0]
        pred = Predictor(data, {"ours": asset}, laine=nets.get("laine"), dam=nets.get("lombardi"))
        ms = _val_rmse(pred, data, "mean_shape")
        for m in ["ours"] + [m for m in ("laine", "lombardi") if m in pred.methods()]:
            r = _val_rmse(pred, data, m)
            label = run if m == "ours" else m
            print(f"{label}: val {r:.5f} ({r / ms:.3f}x the mean shape's {ms:.5f}; best.pt step {ck.get('step')})"
                  if m == "ours" else f"{label}: val {r:.5f} ({r / ms:.3f}x)")


if __name__ == "__main__":
    main()
