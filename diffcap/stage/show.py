"""Pictures of a dome a person would look at: units, polarizer axes, camera frusta; a timing diagram."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..core.atomic import atomic_path  # noqa: E402
from .schedule import subframes  # noqa: E402

_GROUP_COLOURS = ("tab:orange", "tab:blue")
_VIEWS = {"front": (0, -90), "side": (0, 0), "top": (89, -90), "oblique": (25, -60)}


def _frustum_lines(cam, depth: float):
    """World-space line segments of a camera frustum of length ``depth`` (metres)."""
    corners_px = np.array([[0, 0], [cam.width - 1, 0], [cam.width - 1, cam.height - 1], [0, cam.height - 1]], float)
    Kinv = np.linalg.inv(cam.K)
    rays = (Kinv @ np.c_[corners_px, np.ones(4)].T).T * depth
    pts = (rays - cam.t) @ cam.R  # camera -> world: R^T (x - t)
    C = cam.center
    segs = [(C, p) for p in pts] + [(pts[i], pts[(i + 1) % 4]) for i in range(4)]
    return segs


def _plot_dome(ax, dome):
    # Matplotlib's 3D axes use z up: plot world (x, y, z) as (x, z, y) so +y is up in the picture.
    def P(a):
        a = np.asarray(a)
        return a[..., 0], a[..., 2], a[..., 1]

    u = dome.unit_pos
    ax.scatter(*P(u), s=6, c="k", depthshade=False)
    axis_len = 0.06
    for g, col in enumerate(_GROUP_COLOURS):
        sel = np.nonzero(dome.led_group == g)[0][::3]  # one LED per group and unit
        p = dome.led_pos[sel]
        a = dome.led_pol_axis[sel] * axis_len
        for s, e in zip(p - a, p + a):
            ax.plot(*P(np.stack([s, e])), color=col, lw=1.0)
    for cam in dome.cameras:
        col = "tab:red" if cam.kind == "high_speed" else "tab:green"
        for s, e in _frustum_lines(cam, 0.35 if cam.kind == "machine_vision" else 0.5):
            ax.plot(*P(np.stack([s, e])), color=col, lw=0.6)
    ax.scatter(*P(np.zeros((1, 3))), s=40, c="m", marker="*")
    r = dome.config.lights.radius * 1.1
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_zlim(-r, r)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_zlabel("y (m)")
    ax.set_box_aspect((1, 1, 1))


def dome_figure(dome, path: str | Path) -> Path:
    """PNG with the dome from four viewpoints (units, polarizer axes per group, camera frusta)."""
    fig = plt.figure(figsize=(14, 11))
    for i, (name, (elev, azim)) in enumerate(_VIEWS.items()):
        ax = fig.add_subplot(2, 2, i + 1, projection="3d")
        _plot_dome(ax, dome)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(name)
    lc = dome.config.lights
    fig.suptitle(f"{dome.config.name}: {dome.n_units} units x {lc.leds_per_unit} LEDs, radius {lc.radius} m; "
                 f"polarizer axes: {lc.groups[0]} (orange) / {lc.groups[1]} (blue); "
                 f"frusta: machine vision (green), high speed (red)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return Path(path)


def timing_figure(dome, path: str | Path) -> Path:
    """PNG timing diagram of one 1/24 s interval: triggers, exposures, pattern and group per slot."""
    subs = subframes(dome)
    T = dome.subframe_period
    fig, ax = plt.subplots(figsize=(16, 4.8))
    rows = {"MV trigger (24 Hz)": 4, "HS trigger (912 Hz)": 3, f"group {dome.config.lights.groups[0]}": 2,
            f"group {dome.config.lights.groups[1]}": 1, "MV exposure": 0}
    slot = dome.config.timing.machine_vision_slot
    mv = dome.cameras_of("machine_vision")
    mv_exp = mv[0].exposure_s if mv else T
    ax.vlines([0.0], rows["MV trigger (24 Hz)"] - 0.3, rows["MV trigger (24 Hz)"] + 0.3, color="tab:green", lw=2)
    for s in subs:
        t0 = s.time_offset * 1e3
        ax.vlines([t0], rows["HS trigger (912 Hz)"] - 0.3, rows["HS trigger (912 Hz)"] + 0.3, color="tab:red", lw=1)
        for gi, gname in enumerate(dome.config.lights.groups):
            if s.spec.group in (gname, "both"):
                y = rows[f"group {gname}"]
                col = "0.6" if s.spec.role == "tracking" else _GROUP_COLOURS[gi]
                ax.add_patch(plt.Rectangle((t0, y - 0.3), T * 1e3 * 0.9, 0.6, color=col))
                ax.text(t0 + T * 0.45e3, y, s.spec.pattern, ha="center", va="center", fontsize=6, rotation=90)
    ax.add_patch(plt.Rectangle((subs[slot].time_offset * 1e3, -0.3), mv_exp * 1e3, 0.6, color="tab:green"))
    ax.set_yticks(list(rows.values()), list(rows.keys()))
    ax.set_xlim(-0.5, dome.frame_period * 1e3 + 0.5)
    ax.set_ylim(-0.8, 4.8)
    ax.set_xlabel("time from the frame trigger (ms)")
    ax.set_title(f"{len(subs)} subframes per 1/{dome.config.timing.machine_vision_hz:g} s "
                 f"(grey: full-on tracking, both groups)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return Path(path)
