"""``diffcap train`` under torchrun (2 CPU processes, gloo): the same losses as one process with the
same global batch, only rank 0 writes the run folder, and a DDP run resumes bit-for-bit.

Tolerance of the loss comparison: the test trains stage 2 (the mapping network), which draws no
VAE noise, so one process and two differ only in how the gradient's batch mean is summed (one
sum over 4 samples vs two sums over 2, averaged by DDP's all-reduce): float32 rounding, a few
ulps (~1e-7 relative) per gradient entry. Adam's update m / sqrt(v) carries such a relative
difference through unchanged in size, so after 4 steps the losses agree to a few times 1e-7;
``RTOL`` = 1e-5 is ~100 float32 ulps, far below the step-to-step change of the loss (tens of %).
"""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import pytest

RTOL = 1e-5
SCHEDULE = ["schedule.stage1_steps=0", "schedule.stage2_steps=4", "schedule.stage3_steps=0",
            "schedule.eval_interval=4", "schedule.log_interval=1", "optim.batch_size=4"]
ENV = dict(os.environ, DIFFCAP_NO_PROGRESS="1", OMP_NUM_THREADS="1")


@pytest.fixture(scope="module")
def toy_set(tmp_path_factory):
    from diffcap.core import mitsuba_env
    from diffcap.dataset.from_truth import BuildConfig, build_from_truth
    from diffcap.dataset.toy import ToyPerformer

    mitsuba_env.init("rgb")
    out = tmp_path_factory.mktemp("toyset")
    build_from_truth(ToyPerformer(n_frames=16, segment_length=4, seed=3, texture_size=128), out, BuildConfig(spp=2))
    return out


def _torchrun(*args):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "diffcap", "train", "tiny", *map(str, args)]
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def _sets(sched):
    return [a for s in sched for a in ("--set", s)]


def _rows(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in csv.DictReader(f)]


def test_two_processes_give_the_losses_of_one(toy_set, tmp_path):
    from diffcap.asset.train import load_config, train

    one, two = tmp_path / "one", tmp_path / "two"
    train(load_config("tiny", SCHEDULE), toy_set, one)
    _torchrun("--data", toy_set, "--out", two, *_sets(SCHEDULE))
    ra, rb = _rows(one / "metrics.csv"), _rows(two / "metrics.csv")
    assert [r["step"] for r in ra] == [r["step"] for r in rb] == ["1", "2", "3", "4"]
    for a, b in zip(ra, rb):
        for k, va in a.items():
            if va not in ("", None) and k not in ("step", "stage"):
                assert float(b[k]) == pytest.approx(float(va), rel=RTOL, abs=0), (a["step"], k)
    assert float(ra[0]["loss"]) != pytest.approx(float(ra[-1]["loss"]), rel=0.01)  # it trained
    # rank 0 alone wrote the folder: the same files as one process, the manifest counts 2 processes
    files = lambda root: sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert files(one) == files(two)
    man = json.loads((two / "manifest.json").read_text())
    assert man["status"] == "complete" and man["processes"] == 2


@pytest.mark.slow  # three torchrun launches
def test_ddp_resume_is_bit_for_bit(toy_set, tmp_path):
    sched = SCHEDULE[:2] + ["schedule.stage3_steps=4"] + SCHEDULE[3:]  # stage 3 draws VAE noise per rank
    a, b = tmp_path / "a", tmp_path / "b"
    _torchrun("--data", toy_set, "--out", a, *_sets(sched))
    _torchrun("--data", toy_set, "--out", b, "--stage", "2", *_sets(sched))
    _torchrun("--data", toy_set, "--out", b, "--resume", *_sets(sched))
    ra, rb = _rows(a / "metrics.csv"), _rows(b / "metrics.csv")
    assert len(ra) == 8 and ra == rb


def test_the_global_batch_splits_into_contiguous_rank_slices():
    import torch

    from diffcap.asset.distributed import Ranks, local_batch, shard
    from diffcap.core.errors import ConfigError

    x, y = torch.arange(6), torch.arange(6) * 10
    assert [local_batch(6, Ranks(r, 3)) for r in range(3)] == [slice(0, 2), slice(2, 4), slice(4, 6)]
    a, b = shard(Ranks(1, 2), x, y)
    assert a.tolist() == [3, 4, 5] and b.tolist() == [30, 40, 50]
    assert shard(Ranks(), x) is x  # one process: the batch itself
    with pytest.raises(ConfigError, match="optim.batch_size = 3 does not split over 2 processes"):
        local_batch(3, Ranks(0, 2))
    with pytest.raises(ConfigError, match="optim.e2e_batch_size = 9 does not split over 2 processes"):
        local_batch(9, Ranks(0, 2), "optim.e2e_batch_size")
