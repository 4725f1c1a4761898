"""Figures of ``diffcap validate`` that a person reads without the report.

Every panel has a title, every error map a colour bar with its unit, and every scale is either
chosen from the data (a rounded-up 95th percentile, stated in the colour bar's label) or given.
Histograms end in an explicit overflow bar ("> vmax") instead of piling the clipped tail into
the last bin. All figures are written atomically (diffcap.core.atomic).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.atomic import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    _plt().close(fig)


def nice_ceiling(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k that is >= x (x > 0); 1 for x <= 0 or nan."""
    if not (x > 0) or not math.isfinite(x):
        return 1.0
    e = 10.0 ** math.floor(math.log10(x))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * e >= x * (1 - 1e-9):
            return m * e
    return 10.0 * e


def data_scale(values: list[np.ndarray], pct: float = 95.0) -> float:
    """A shared colour scale: the rounded-up ``pct`` percentile of all finite values."""
    v = np.concatenate([np.asarray(x, np.float64).ravel() for x in values]) if values else np.zeros(0)
    v = v[np.isfinite(v)]
    return nice_ceiling(float(np.percentile(v, pct))) if v.size else 1.0


@dataclass(frozen=True)
class Panel:
    """One error map: ``value`` float (H, W), shown where ``mask`` (bool (H, W)), on [0, vmax]."""

    title: str
    value: np.ndarray
    mask: np.ndarray
    unit: str
    vmax: float


def error_grid(path: Path, rows: list[list[Panel]], row_labels: list[str], suptitle: str) -> None:
    """A grid of error maps (one row per camera or map): titles, per-panel colour bars with units.

    Pixels outside a panel's mask are grey; values above ``vmax`` show in the colour map's top
    colour, and the colour bar says "(clipped at vmax)".
    """
    plt = _plt()
    nr, nc = len(rows), max(len(r) for r in rows)
    h0, w0 = rows[0][0].value.shape[:2]
    aspect = w0 / max(h0, 1)
    fig, axes = plt.subplots(nr, nc, figsize=(nc * (2.2 * aspect + 1.0), nr * 2.3 + 0.6), dpi=110, squeeze=False)
    cmap = plt.get_cmap("magma").with_extremes(bad="0.75")
    for i, row in enumerate(rows):
        for j in range(nc):
            ax = axes[i][j]
            if j >= len(row):
                ax.axis("off")
                continue
            p = row[j]
            img = np.ma.masked_where(~np.asarray(p.mask, bool), np.asarray(p.value, np.float32))
            im = ax.imshow(img, cmap=cmap, vmin=0.0, vmax=p.vmax, interpolation="nearest")
            ax.set_title(f"{row_labels[i]}: {p.title}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
            cb.set_label(f"{p.unit} (clipped at {p.vmax:g})", fontsize=7)
            cb.ax.tick_params(labelsize=6)
    import textwrap

    fig.suptitle(textwrap.fill(suptitle, int(13 * fig.get_figwidth())), fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def hist_overflow(path: Path, series: dict[str, np.ndarray], xlabel: str, vmax: float, title: str,
                  bins: int = 40) -> None:
    """Step histograms of ``series`` on [0, vmax] plus one overflow bar per series for values > vmax.

    The y axis is the fraction of each series' samples per bin (the overflow bar's height is
    the fraction above vmax, also written in the legend).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.6), dpi=110)
    edges = np.linspace(0.0, vmax, bins + 1)
    width = edges[1] - edges[0]
    names = [k for k, x in series.items() if np.asarray(x).size]
    for i, name in enumerate(names):
        x = np.asarray(series[name], np.float64)
        cnt, _ = np.histogram(np.clip(x, 0, None), bins=edges)
        frac = cnt / x.size
        over = float((x > vmax).mean())
        line = ax.stairs(frac, edges, label=f"{name}: mean {x.mean():.2f}, median {np.median(x):.2f}, "
                                            f"> {vmax:g}: {100 * over:.1f} %, n={x.size}")
        xo = vmax + width * (1.5 + 1.2 * i)
        ax.bar(xo, over, width=width, color=line.get_edgecolor(), alpha=0.8)
    ax.axvline(vmax + 0.5 * width, color="0.5", lw=0.8, ls=":")
    ax.set_xlim(0, vmax + width * (2.5 + 1.2 * max(len(names) - 1, 0)))
    ticks = list(np.linspace(0, vmax, 6))
    ax.set_xticks(ticks + [vmax + width * (1.5 + 0.6 * max(len(names) - 1, 0))])
    ax.set_xticklabels([f"{t:g}" for t in ticks] + [f"> {vmax:g}"], fontsize=7)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of samples per bin")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def curves(path: Path, x: list, ys: dict[str, list], xlabel: str, ylabel: str, title: str) -> None:
    """Line plot of named series over x (a title, labelled axes, a legend)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.6), dpi=110)
    for name, y in ys.items():
        ax.plot(x[: len(y)] if len(x) >= len(y) else x, y, marker="o", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def bars(path: Path, categories: list[str], series: dict[str, list[float]], ylabel: str, title: str) -> None:
    """Grouped bar chart: one group per category, one bar per named series (values written above the bars)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.6), dpi=110)
    k = max(len(series), 1)
    w = 0.8 / k
    x = np.arange(len(categories), dtype=np.float64)
    for i, (name, vals) in enumerate(series.items()):
        b = ax.bar(x + (i - (k - 1) / 2) * w, vals, width=w, label=name)
        ax.bar_label(b, fmt="%.2f", fontsize=6)
    ax.set_xticks(x)
    ax.set_xticklabels(categories, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def curve_panels(path: Path, x: list, panels: list[tuple[str, dict[str, list]]], xlabel: str, title: str) -> None:
    """Line plots side by side, one per unit: ``panels`` = [(y label with its unit, {series name: values})]."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels), 3.6), dpi=110, squeeze=False)
    for ax, (ylabel, ys) in zip(axes[0], panels):
        for name, y in ys.items():
            ax.plot(x[: len(y)], y, marker="o", label=name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
