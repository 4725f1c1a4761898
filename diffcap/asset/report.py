"""Held-out metrics, reconstruction previews and loss plots of a training run.

Metrics (one split, ``"val"`` during training, ``"test"`` once at the end; un-augmented):
- ``geo_rmse_vae``: RMSE over mesh texels and xyz of the geometry VAE's reconstruction
  D_g(E_g(G)) vs G, normalised [-1, 1] units (``data.GeometryNorm``).
- ``geo_rmse_infer``: the same for Eq. 19 from every view's crop, D_g(M_e(E_e(I))) with the
  canonical pose; ``geo_rmse_infer_mm`` in millimetres.
- ``geo_rmse_mean_shape``: the baseline predicting the mean training geometry map for every frame.
- ``tex_l1_vae`` / ``tex_l1_infer`` / ``tex_l1_neutral``: mean absolute error of the 7-channel stack
  over the face texels (``data.texture_face_mask``): VAE reconstruction, Eq. 19 from the crops,
  and the neutral-texture baseline; ``*_wrinkle``: the same over ``data.texture_wrinkle_mask``
  (the most dynamic fifth of the face in the training frames).
- ``expr_l1``: expression VAE reconstruction L1 of the test crops (scaled units).
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import torch

from ..core import preview


def _rmse(a, b, m):
    d2 = ((a - b) ** 2 * m).sum()
    return float(torch.sqrt(d2 / (m.sum() * a.shape[1]).clamp_min(1)))


def _masked_l1(a, b, m):
    return float(((a - b).abs() * m).sum() / (m.sum() * a.shape[0] * a.shape[1]).clamp_min(1))


def texture_l1(T_hat: torch.Tensor, T: torch.Tensor, data) -> dict[str, float]:
    """Face and wrinkle-region L1 of stacks (B, 7, T, T) against truth: {"face": ., "wrinkle": .}."""
    fm, wm = data.texture_face_mask.to(T.device), data.texture_wrinkle_mask.to(T.device)
    return {"face": _masked_l1(T_hat, T, fm), "wrinkle": _masked_l1(T_hat, T, wm)}


@torch.no_grad()
def evaluate(model, data, dev, split: str = "val") -> dict[str, float]:
    """The metrics of the module doc on ``split`` (``"val"`` or ``"test"``)."""
    idx = {"val": data.val_idx, "test": data.test_idx, "train": data.train_idx}[split]
    G, M, T = data.geometry[idx].to(dev), data.geometry_mask[idx].to(dev), data.textures[idx].to(dev)
    eg = model.geom.encode(G)
    G_vae = model.geom.decode(eg["geo"][0], eg["pose"][0])
    T_vae = model.tex.decode(model.tex.encode(T)["tex"][0])
    mean_shape = data.train_mean("geometry").to(dev)
    V = len(data.views)
    g_inf, t_inf, e_l1 = [], [], []
    for v in range(V):
        I = data.images[idx, v].to(dev)
        Gi, _, Ti = model.infer(I)
        g_inf.append(_rmse(Gi, G, M))
        t_inf.append(texture_l1(Ti, T, data))
        e = model.expr.encode(I)
        e_l1.append(float((model.expr.decode(e["exp"][0], e["view"][0]) - I).abs().mean()))
    out = {"geo_rmse_vae": _rmse(G_vae, G, M), "geo_rmse_infer": float(np.mean(g_inf)),
           "geo_rmse_mean_shape": _rmse(mean_shape.expand_as(G), G, M),
           "expr_l1": float(np.mean(e_l1))}
    for name, res in (("vae", texture_l1(T_vae, T, data)), ("neutral", texture_l1(data.neutral[None].to(dev).expand_as(T), T, data)),
                      ("infer", {k: float(np.mean([t[k] for t in t_inf])) for k in ("face", "wrinkle")})):
        out[f"tex_l1_{name}"] = res["face"]
        out[f"tex_l1_{name}_wrinkle"] = res["wrinkle"]
    out["geo_rmse_infer_mm"] = out["geo_rmse_infer"] * data.norm.scale * 1000.0
    return out


def _to8(x: torch.Tensor, kind: str) -> np.ndarray:
    a = x.detach().cpu().float().permute(1, 2, 0).numpy()
    if kind == "img":
        return preview.linear_to_srgb8(a, 1.0)
    if kind == "geo":
        return preview.normals_to_rgb8(np.clip(a, -1, 1))
    return preview.linear_to_srgb8(np.clip(a, 0, 1), 1.0)


@torch.no_grad()
def save_previews(model, data, dev, path: Path, n: int = 3, step: int | None = None) -> Path:
    """A titled grid: one row per held-out frame (validation, else training), columns [input crop
    (view 0) | its expression-VAE reconstruction | true geometry map | inferred geometry map | true
    albedo | inferred albedo] (geometry maps: head-frame x, y, z in [-1, 1] shown as r, g, b)."""
    split = "val" if data.val_idx else "train"
    idx = (data.val_idx or data.train_idx)[:n]
    tiles, rows = [], []
    size = data.images.shape[-1]

    def fit(img8):
        import cv2

        return cv2.resize(img8, (size, size), interpolation=cv2.INTER_NEAREST)

    for k in idx:
        I = data.images[k, 0:1].to(dev)
        e = model.expr.encode(I)
        rec = model.expr.decode(e["exp"][0], e["view"][0])
        Gi, _, Ti = model.infer(I)
        tiles += [_to8(I[0] / 2, "img"), _to8(rec[0] / 2, "img"), fit(_to8(data.geometry[k], "geo")),
                  fit(_to8(Gi[0], "geo")), fit(_to8(data.textures[k, :3], "tex")), fit(_to8(Ti[0, :3], "tex"))]
        rows.append(f"{split} frame {data.frame_ids[k]}")
    cols = ["input crop", "E_e/D_e recon", "geometry: truth", "geometry: inferred", "albedo: truth", "albedo: inferred"]
    title = (f"step {step}: " if step is not None else "") + (
        f"{split} frames, view {data.views[0]}; crops at exposure 0.5, sRGB; geometry maps xyz in [-1, 1] as rgb")
    return preview.write_png(path, preview.titled_grid(tiles, 6, cols, rows, title))


_GROUP_TITLES = {"loss": "total loss", "expr": "expression VAE", "geom": "geometry VAE", "tex": "texture VAE",
                 "map": "mapping MLP", "e2e": "end-to-end", "render": "render loss", "geo": "geometry RMSE",
                 "expr_l1": "expression L1"}


def _grouped_plot(plt, rows, cols, sep: str, ylog: bool, title: str):
    """One subplot per network (the column prefix before ``sep``), x = step, with stage boundaries."""
    groups: dict[str, list[str]] = {}
    for c in cols:
        groups.setdefault(c.split(sep)[0], []).append(c)
    n = len(groups)
    nc = min(3, n)
    nr = (n + nc - 1) // nc
    fig, axes = plt.subplots(nr, nc, figsize=(4.2 * nc, 2.9 * nr), squeeze=False)
    starts = []
    for a, b in zip(rows, rows[1:]):
        if a.get("stage") != b.get("stage"):
            starts.append(int(b["step"]))
    for k, (g, cs) in enumerate(groups.items()):
        ax = axes[k // nc][k % nc]
        for c in cs:
            pts = [(int(r["step"]), float(r[c])) for r in rows if r[c] not in ("", None)]
            if pts:
                ax.plot(*zip(*pts), label=c, lw=1)
        for s0 in starts:
            ax.axvline(s0, color="0.6", lw=0.7, ls=":")
        if ylog and all(float(r[c]) > 0 for c in cs for r in rows if r[c] not in ("", None)):
            ax.set_yscale("log")
        ax.set_title(_GROUP_TITLES.get(g, g), fontsize=9)
        ax.set_xlabel("step (dotted: stage boundaries)", fontsize=7)
        ax.set_ylabel("value (log)" if ax.get_yscale() == "log" else "value", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
    for k in range(n, nr * nc):
        axes[k // nc][k % nc].axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_run(out: Path) -> None:
    """``losses.png`` from metrics.csv and ``eval.png`` from eval.csv (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name, ylog in (("metrics", True), ("eval", True)):
        p = Path(out) / f"{name}.csv"
        if not p.is_file():
            continue
        with open(p, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            continue
        cols = [c for c in rows[0] if c not in ("step", "stage", "samples_per_s") and any(r[c] for r in rows)]
        fig = _grouped_plot(plt, rows, cols, "." if name == "metrics" else "_", ylog,
                            "training losses per network" if name == "metrics" else "held-out metrics")
        from ..core.atomic import atomic_path

        with atomic_path(Path(out) / ("losses.png" if name == "metrics" else "eval.png")) as tmp:
            fig.savefig(tmp, dpi=90)
        plt.close(fig)
