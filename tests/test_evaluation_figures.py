"""Figures of the evaluation report: legends never cover the data (they sit right of the axes)."""
from __future__ import annotations

import numpy as np

from diffcap.evaluation import figures


def _drawn(monkeypatch, draw):
    """The matplotlib figure ``draw`` makes, laid out and kept open (instead of written and closed)."""
    kept = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: kept.append(fig) or path)
    draw()
    (fig,) = kept
    fig.canvas.draw()
    return fig


def _assert_legend_outside(fig):
    r = fig.canvas.get_renderer()
    (ax,) = fig.axes
    leg, box = ax.get_legend().get_window_extent(r), ax.get_window_extent(r)
    assert leg.x0 >= box.x1, (leg, box)  # right of the axes, so no bar or line is hidden
    assert leg.x1 <= fig.bbox.x1 and leg.y1 <= fig.bbox.y1  # and inside the image
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_bar_and_curve_legends_lie_outside_the_axes(monkeypatch, tmp_path):
    groups = ["train:v00", "train:v01", "novel:az+55_el+0"]
    series = {"ours": [0.0160, 0.0158, 0.0161], "no_disentangle": [0.0168, 0.0164, 0.0169]}  # bars up to the top
    _assert_legend_outside(_drawn(monkeypatch, lambda: figures.bars(
        tmp_path / "b.png", "geometry RMSE vs input view", groups, series, "geometry RMSE (normalised units)")))
    _assert_legend_outside(_drawn(monkeypatch, lambda: figures.curves(
        tmp_path / "c.png", "per frame", np.arange(3), series, "frame id", "geometry RMSE", refs={"paper": 0.0102})))


def test_per_frame_curves_do_not_join_segments(monkeypatch, tmp_path):
    """Frame ids 16, 17, 48, 49: the drawn line breaks between 17 and 48 (a NaN point), not within
    a segment; non-integer x are drawn as given, and without ``frames`` nothing is broken."""
    fig = _drawn(monkeypatch, lambda: figures.curves(tmp_path / "c.png", "t", [16, 17, 48, 49],
                                                     {"ours": [1.0, 2.0, 3.0, 4.0]}, "frame", "err", frames=True))
    x, y = fig.axes[0].lines[0].get_data()
    assert np.array_equal(x, [16, 17, np.nan, 48, 49], equal_nan=True)
    assert np.array_equal(y, [1, 2, np.nan, 3, 4], equal_nan=True)
    assert np.array_equal(figures.break_gaps([0.5, 2.5], [1, 2])[0], [0.5, 2.5])
    fig = _drawn(monkeypatch, lambda: figures.curves(tmp_path / "d.png", "t", [50, 100], {"loss": [1.0, 2.0]}, "step", "l"))
    assert np.array_equal(fig.axes[0].lines[0].get_data()[0], [50, 100])
