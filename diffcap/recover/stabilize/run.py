"""``diffcap recover stabilize RECOVERED --out DIR``: train Phi on a recovered sequence (or load a
checkpoint) and write the stabilized textures of every frame.

Input: the output of ``diffcap recover photometric`` (``frames/fNNNN/maps.exr`` with layers
``albedo``, ``specular``, ``normal_tangent``, ``weight``). The neutral frame's albedo is the
target N: ``neutral_frame`` (-1: the first frame). Phi is trained at ``train_size`` texels (area
downsampling) and its warp is upsampled to the maps' resolution (texel units scaled).

Output::

    DIR/config.toml, manifest.json         run folder
    DIR/phi.pt                             checkpoint (weights + architecture args)
    DIR/frames/fNNNN/maps.exr              stabilized albedo.RGB, specular, normal_tangent.XYZ, weight
                                           (diffcap.recover.mapfiles)
    DIR/frames/fNNNN/warp.exr              flow.UV (texels at the maps' resolution)
    DIR/frames/fNNNN/wrinkle.exr           wrinkle.RGB (train size)
    DIR/losses.json                        training history
    DIR/previews/before_after.png          per frame: |T_t - N| before | after (false colour), and albedo
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ...core import exr
from ...core.atomic import write_text
from ...core.errors import InputError
from ...core.preview import colormap8, linear_to_srgb8, titled_grid, write_png
from ...core.frames import frame_dir
from ...core.runfolder import RunFolder, progress
from .. import mapfiles
from . import model as S


@dataclass(frozen=True)
class StabilizeRunConfig:
    """A stabilization run (eval/stabilize_*.toml)."""

    net: S.StabilizeConfig = field(default_factory=S.StabilizeConfig)
    """Phi and its training."""
    train_size: int = 256
    """Texture side Phi is trained and evaluated at (maps are area-downsampled to it)."""
    neutral_frame: int = -1
    """Frame whose albedo is the neutral N (-1: the first frame processed)."""


def _frames_of(root: Path) -> list[int]:
    fr = mapfiles.map_frames(root)
    if not fr:
        raise InputError(f"{root}: no frames/fNNNN/maps.exr (run 'diffcap recover photometric' first)")
    return fr


def read_maps(root: Path, f: int) -> dict[str, np.ndarray]:
    """albedo (H, W, 3), specular (H, W), normal_tangent (H, W, 3), weight (H, W) of a recovered frame."""
    m = mapfiles.read_maps(root, f)
    out = {k: m[k] for k in ("albedo", "specular", "normal_tangent")}
    out["weight"] = m["weight"] if "weight" in m else np.ones(out["specular"].shape, np.float32)
    return out


def _down(a: np.ndarray, size: int) -> np.ndarray:
    return np.ascontiguousarray(cv2.resize(np.asarray(a, np.float32), (size, size), interpolation=cv2.INTER_AREA))


def before_after_sheet(albedo: np.ndarray, stabilized: np.ndarray, neutral: np.ndarray, mask: np.ndarray,
                       n: int = 6) -> np.ndarray:
    """uint8 sheet: rows of |T - N| before, after (false colour, 0..0.1) and the stabilized albedo."""
    tiles = []
    idx = np.linspace(0, len(albedo) - 1, min(n, len(albedo))).round().astype(int)
    for k in idx:
        for img in (albedo[k], stabilized[k]):
            e = np.abs(img - neutral).mean(-1) * (mask > 0.5)
            tiles.append(colormap8(e, 0.0, 0.1))
        tiles.append(linear_to_srgb8(stabilized[k], 1.0))
    return titled_grid(tiles, 3, ["|T - N| before (0-0.1)", "|T - N| after (0-0.1)", "stabilized albedo (sRGB)"],
                       [f"sequence index {k}" for k in idx], "stabilization: albedo departure from the neutral, viridis")


def run_stabilize(recovered, out, cfg: StabilizeRunConfig = StabilizeRunConfig(), frames=None,
                  checkpoint: str | None = None, preset: str = ""):
    """Train (or load) Phi and stabilize every frame; returns (RunFolder, metrics dict)."""
    root = Path(recovered)
    avail = _frames_of(root)
    frames = list(frames) if frames is not None else avail
    missing = [f for f in frames if f not in avail]
    if missing:
        raise InputError(f"{root}: frame(s) {missing} have no maps.exr (has {avail})")
    nf = frames[0] if cfg.neutral_frame < 0 else cfg.neutral_frame
    if nf not in avail:
        raise InputError(f"{root}: neutral frame {nf} has no maps.exr")
    maps = {f: read_maps(root, f) for f in progress(sorted(set(frames) | {nf}), desc="read maps")}
    shape = maps[nf]["albedo"].shape
    bad = [f for f in frames if maps[f]["albedo"].shape != shape]
    if bad:
        raise InputError(f"{root}: frame(s) {bad} have a texture size different from the neutral's {shape[:2]}")
    s = cfg.train_size
    A = np.stack([_down(maps[f]["albedo"], s) for f in frames])
    N = _down(maps[nf]["albedo"], s)
    M = (_down((maps[nf]["weight"] > 0).astype(np.float32), s) > 0.99).astype(np.float32)
    run = RunFolder(out, "recover.stabilize", cfg, seed=cfg.net.seed,
                    extra={"recovered": str(root.resolve()), "preset": preset, "frames": frames, "neutral_frame": nf,
                           "checkpoint": checkpoint})
    outp = Path(out)
    if checkpoint:
        net = S.load_checkpoint(checkpoint, cfg.net)
        hist = []
    else:
        net, hist = S.train(A, N, M, cfg.net, progress=lambda r: progress(r, desc="train Phi"))
        S.save_checkpoint(outp / "phi.pt", net, {"neutral_frame": nf, "train_size": s})
    flows, wr = S.predict(net, A, N, M)
    stab_small = []
    for k, f in enumerate(progress(frames, desc="stabilize")):
        m = maps[f]
        a, sp, nt = S.apply(flows[k], m["albedo"], m["specular"], m["normal_tangent"])
        w, _, _ = S.apply(flows[k], m["weight"][..., None].repeat(3, -1))
        full_flow = cv2.resize(flows[k], (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR) * np.array(
            [shape[1] / s, shape[0] / s], np.float32)
        d = frame_dir(outp, f)
        exr.write_exr(d / "warp.exr", {"flow": full_flow}, components={"flow": "UV"}, metadata={"frame": f})
        exr.write_exr(d / "wrinkle.exr", {"wrinkle": wr[k]}, metadata={"frame": f, "size": s})
        mapfiles.write_maps(outp, f, {"albedo": a, "specular": sp, "normal_tangent": nt, "weight": w[..., 0]},
                            neutral_frame=nf)  # last: marks the frame complete
        stab_small.append(_down(a, s))
    stab_small = np.stack(stab_small)
    write_png(outp / "previews" / "before_after.png", before_after_sheet(A, stab_small, N, M))
    m = M > 0.5
    metrics = {"frames": frames, "neutral_frame": nf, "train_size": s,
               "l1_to_neutral_before": [float(np.abs(a - N)[m].mean()) for a in A],
               "l1_to_neutral_after": [float(np.abs(a - N)[m].mean()) for a in stab_small],
               "mean_flow_texels": [float(np.linalg.norm(f, axis=-1)[m].mean()) for f in flows]}
    write_text(outp / "losses.json", json.dumps(hist, indent=1))
    write_text(outp / "metrics.json", json.dumps(metrics, indent=1))
    run.finish()
    return run, metrics
