"""The asset's frame loader: in memory vs memory-mapped (streaming), throughput and peak memory.

    .venv/bin/python benchmarks/bench_loader.py SET [--replicate 200] [--preset default]
        [--workers 2] [--batches 50] [--scratch DIR]

``SET`` is a training set; ``--replicate N`` first makes an N-frame set from it in ``--scratch``
(frame folders hard-linked under new ids, split recomputed: a big set at no render cost). Each
loader then runs in its own process (so the peak RSS is its own): it reads every frame at the
preset's model sizes (``read frames/s``; ``--workers`` DataLoader worker processes) and draws
``--batches`` random training batches of the preset's batch size as the stage-1 step does
(expression triplet, geometry pair, texture frames), reporting ``batch frames/s`` and the
process's peak RSS (``ru_maxrss``, workers excluded). One line per loader.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def replicate(src: Path, n: int, out: Path) -> Path:
    """An n-frame copy of the set at ``src`` in ``out``: frames cycled, hard-linked, one segment per
    source segment pass; split by :func:`diffcap.dataset.layout.segment_splits`."""
    from diffcap.core.frames import frame_rel as frame_dir
    from diffcap.dataset.layout import segment_splits

    index = json.loads((src / "index.json").read_text())
    frames = index["frames"]
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for name in ("neutral",):
        shutil.copytree(src / name, out / name, copy_function=os.link)
    for name in ("lights.json", "dome.toml"):
        if (src / name).is_file():
            os.link(src / name, out / name)
    new = []
    for k in range(n):
        f = frames[k % len(frames)]
        rep = k // len(frames)
        shutil.copytree(src / frame_dir(f["id"]), out / frame_dir(k), copy_function=os.link)
        new.append({**f, "id": k, "time": k / 24.0, "segment": f"r{rep:03d}_{f['segment']}"})
    segs = list(dict.fromkeys(f["segment"] for f in new))
    val, test = segment_splits(segs, 0.2, 0.25)
    index["frames"] = new
    index["split"] = {"train": [s for s in segs if s not in val + test], "val": val, "test": test}
    (out / "index.json").write_text(json.dumps(index))
    return out


def run_one(data: str, preset: str, stream: bool, workers: int, batches: int, cache: str) -> dict:
    import torch

    from diffcap.asset.data import AssetData
    from diffcap.asset.train import load_config
    from diffcap.dataset.layout import TrainingSet

    torch.set_num_threads(1)
    cfg = load_config(preset)
    m, B = cfg.model, cfg.optim.batch_size
    ts = TrainingSet.open(data)
    t0 = time.perf_counter()
    d = AssetData(ts, m.image_size, m.geometry_size, m.texture_size, cache=cache if stream else None, workers=workers)
    t_read = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        trip = d.expression_triplet(B, gen)
        t, s = d.geometry_pair(B, 2, gen)
        g = (d.geometry[t], d.geometry[s], d.geometry_mask[t], d.geometry_mask[s])
        tx = d.textures[d.frames_batch(B, gen)]
        n += 3 * B + 2 * B + B
        del trip, g, tx
    t_batch = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"loader": "stream" if stream else "memory", "frames": len(ts.frames), "read_frames_per_s": len(ts.frames) / t_read,
            "batch_frames_per_s": n / t_batch, "peak_rss_mb": rss_mb}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("set")
    ap.add_argument("--replicate", type=int, default=0)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batches", type=int, default=50)
    ap.add_argument("--scratch", default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        stream, cache = a.child.split(":", 1)
        print(json.dumps(run_one(a.set, a.preset, stream == "1", a.workers, a.batches, cache)))
        return 0
    scratch = Path(a.scratch or tempfile.mkdtemp(prefix="bench_loader_"))
    data = replicate(Path(a.set), a.replicate, scratch / "set") if a.replicate else Path(a.set)
    for stream in (0, 1):
        cache = scratch / "cache"
        if cache.exists():
            shutil.rmtree(cache)
        out = subprocess.run([sys.executable, __file__, str(data), "--preset", a.preset, "--workers", str(a.workers),
                              "--batches", str(a.batches), "--child", f"{stream}:{cache}"],
                             check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"{r['loader']:6s} preset={a.preset} frames={r['frames']} workers={a.workers} "
              f"read {r['read_frames_per_s']:.1f} frames/s, batches {r['batch_frames_per_s']:.0f} frames/s, "
              f"peak RSS {r['peak_rss_mb']:.0f} MB")
    if not a.scratch:
        shutil.rmtree(scratch)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
