"""Figures of an evaluation report (matplotlib, Agg): titles, labelled axes, colour bars with units.

Images are shown sRGB-encoded with one exposure per panel row taken from the truth; error maps
are FLIP (LDR, unitless, 0 = identical .. 1) or geometry error in millimetres.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.atomic import atomic_path
from .metrics import exposure_of, flip_map, srgb_encode


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    _plt().close(fig)
    return Path(path)


def _off(ax):
    ax.set_xticks([])
    ax.set_yticks([])


def relit_panel(path: Path, title: str, truth, preds: dict, truth_mask: np.ndarray) -> Path:
    """Rows = methods: truth | prediction | FLIP error map (colour bar), one lighting and view.
    ``truth`` and ``preds`` values are linear images (H, W, 3)."""
    plt = _plt()
    k = exposure_of(truth, truth_mask > 0.5)
    t8 = srgb_encode(truth * k)
    fig, axs = plt.subplots(len(preds), 3, figsize=(7.2, 2.3 * len(preds)), squeeze=False, layout="constrained")
    for r, (name, img) in enumerate(preds.items()):
        p8 = srgb_encode(np.maximum(img, 0) * k)
        err = flip_map(p8, t8, hdr=False) * (truth_mask > 0.5)
        axs[r, 0].imshow(t8)
        axs[r, 0].set_title("ground truth", fontsize=8)
        axs[r, 1].imshow(p8)
        axs[r, 1].set_title(name, fontsize=8)
        im = axs[r, 2].imshow(err, cmap="magma", vmin=0, vmax=1)
        axs[r, 2].set_title("FLIP error (LDR)", fontsize=8)
        cb = fig.colorbar(im, ax=axs[r, 2], fraction=0.046)
        cb.set_label("FLIP (unitless, 0-1)", fontsize=7)
        for a in axs[r]:
            _off(a)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def light_view_grid(path: Path, title: str, cells: dict, method: str) -> Path:
    """Per-light and per-view panels of one method: rows = lightings, columns = (truth, method)
    per view. ``cells``: {(light, view): {"truth": Render, method: Render}}."""
    plt = _plt()
    lights = list(dict.fromkeys(k[0] for k in cells))
    views = list(dict.fromkeys(k[1] for k in cells))
    fig, axs = plt.subplots(len(lights), 2 * len(views), figsize=(1.9 * 2 * len(views), 1.9 * len(lights)), squeeze=False, layout="constrained")
    for r, L in enumerate(lights):
        for c, v in enumerate(views):
            rr = cells[(L, v)]
            k = exposure_of(rr["truth"].rgb, rr["truth"].alpha > 0.5)
            for j, name in enumerate(("truth", method)):
                ax = axs[r, 2 * c + j]
                ax.imshow(srgb_encode(np.maximum(rr[name].rgb, 0) * k))
                _off(ax)
                if r == 0:
                    ax.set_title(f"{v}: {'ground truth' if name == 'truth' else name}", fontsize=7)
            axs[r, 0].set_ylabel(L, fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def geometry_panel(path: Path, title: str, truth_mm: np.ndarray, preds_mm: dict, mask: np.ndarray) -> Path:
    """Rows = methods: truth depth | predicted depth (z, mm) | per-texel position error (mm)."""
    plt = _plt()
    m = mask > 0.5
    z = truth_mm[..., 2]
    lo, hi = float(z[m].min()), float(z[m].max())
    errs = {n: np.linalg.norm(p - truth_mm, axis=-1) for n, p in preds_mm.items()}
    emax = max(float(np.percentile(e[m], 99)) for e in errs.values()) or 1.0
    fig, axs = plt.subplots(len(preds_mm), 3, figsize=(9.0, 2.5 * len(preds_mm)), squeeze=False, layout="constrained")
    for r, (name, p) in enumerate(preds_mm.items()):
        for c, (img, t, vmin, vmax, cmap, lab) in enumerate((
                (np.where(m, z, np.nan), "ground truth depth", lo, hi, "viridis", "z (mm, head frame)"),
                (np.where(m, p[..., 2], np.nan), f"{name} depth", lo, hi, "viridis", "z (mm, head frame)"),
                (np.where(m, errs[name], np.nan), f"{name} position error", 0, emax, "magma", "error (mm)"))):
            im = axs[r, c].imshow(img, cmap=cmap, vmin=vmin, vmax=vmax)
            axs[r, c].set_title(t, fontsize=8)
            cb = fig.colorbar(im, ax=axs[r, c], fraction=0.046)
            cb.set_label(lab, fontsize=7)
            _off(axs[r, c])
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def break_gaps(x, y) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) with a NaN point wherever integer ``x`` (frame ids) jumps by more than 1, so a line
    plot does not join frames across the gap between two segments."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or not all(float(v).is_integer() for v in x):
        return x, y
    cut = np.flatnonzero(np.diff(x) > 1) + 1
    return np.insert(x, cut, np.nan), np.insert(y, cut, np.nan)


def curves(path: Path, title: str, x, series: dict, xlabel: str, ylabel: str, refs: dict | None = None,
           frames: bool = False) -> Path:
    """Line plot of ``series`` (name -> values over ``x``); ``refs`` name -> constant drawn dashed.
    With ``frames`` (``x`` are frame ids) points are joined only between consecutive frames
    (:func:`break_gaps`)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.6, 3.8), layout="constrained")
    for name, y in series.items():
        ax.plot(*(break_gaps(x, y) if frames else (x, y)), marker="o", ms=3, label=name)
    dashes = [(4, 2), (1, 1.5), (6, 2, 1, 2), (2, 3)]
    for i, (name, y) in enumerate((refs or {}).items()):  # in the legend: close values would overlap as text
        ax.axhline(y, lw=1.0, color="grey", dashes=dashes[i % len(dashes)], label=f"{name} ({y:.4g})")
    if all(float(v).is_integer() for v in x):
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def bars(path: Path, title: str, groups: list[str], series: dict, ylabel: str) -> Path:
    """Grouped bars: ``series`` name -> values per group; the legend right of the axes."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.6, 3.6), layout="constrained")
    n = len(series)
    w = 0.8 / max(n, 1)
    x = np.arange(len(groups))
    for i, (name, vals) in enumerate(series.items()):
        ax.bar(x + (i - (n - 1) / 2) * w, vals, w, label=name)
    ax.set_xticks(x)
    ax.set_xticklabels(groups, fontsize=7, rotation=20)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside the axes: bars fill the top
    return _save(fig, path)


def texture_crops(path: Path, title: str, crops: dict, kind: str = "albedo") -> Path:
    """Side-by-side full-resolution crops (name -> (h, w, 3)) and their error to the first one, with a
    colour bar: ``kind="albedo"``: linear albedo, |error| in reflectance; ``"normal"``: tangent-space
    normals (shown as RGB = (n + 1) / 2), angle error in degrees."""
    plt = _plt()
    names = list(crops)
    ref = crops[names[0]]

    def err(a):
        if kind == "albedo":
            return np.abs(a - ref).mean(-1)
        u = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
        v = ref / np.maximum(np.linalg.norm(ref, axis=-1, keepdims=True), 1e-12)
        return np.degrees(np.arccos(np.clip((u * v).sum(-1), -1.0, 1.0)))

    show = (lambda a: srgb_encode(np.clip(a, 0, 1))) if kind == "albedo" else (lambda a: np.clip((a + 1) / 2, 0, 1))
    label = "albedo error (reflectance)" if kind == "albedo" else "normal error (degrees)"
    errs = {n: err(crops[n]) for n in names}
    emax = max(float(e.max()) for e in errs.values()) or 1.0
    fig, axs = plt.subplots(2, len(names), figsize=(2.4 * len(names), 4.8), squeeze=False, layout="constrained")
    for c, n in enumerate(names):
        axs[0, c].imshow(show(crops[n]))
        axs[0, c].set_title(n, fontsize=8)
        im = axs[1, c].imshow(errs[n], cmap="magma", vmin=0, vmax=emax)
        axs[1, c].set_title(f"{kind} error to {names[0]}", fontsize=8)
        cb = fig.colorbar(im, ax=axs[1, c], fraction=0.046)
        cb.set_label(label, fontsize=7)
        _off(axs[0, c])
        _off(axs[1, c])
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)
