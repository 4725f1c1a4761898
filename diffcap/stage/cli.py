"""``diffcap stage describe|show PRESET``."""
from __future__ import annotations

import json
import time

import numpy as np

from ..core.cliargs import add_out
from ..core.config import to_dict
from ..core.runfolder import RunFolder, prepare_out
from .cameras import write_calibration
from .dome import load_dome
from .schedule import subframes


def describe(dome) -> dict:
    """Counts and key numbers of a dome (what ``stage describe --json`` prints)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(dome.unit_pos).query(dome.unit_pos, k=2)
    nn = d[:, 1]
    kinds = {}
    for c in dome.cameras:
        k = kinds.setdefault(c.kind, {"count": 0, "width": c.width, "height": c.height, "fps": c.fps,
                                      "bit_depth": c.bit_depth, "polarizer_deg": c.polarizer_deg,
                                      "fov_x_deg": round(c.fov_x_deg, 3)})
        k["count"] += 1
    return {
        "name": dome.config.name,
        "light_units": dome.n_units,
        "leds_per_unit": dome.config.lights.leds_per_unit,
        "leds": dome.n_leds,
        "polarization_groups": list(dome.config.lights.groups),
        "cross_group": dome.config.lights.cross_group,
        "dome_radius_m": dome.config.lights.radius,
        "unit_spacing_m": {"mean": float(nn.mean()), "min": float(nn.min()), "max": float(nn.max()),
                           "cv": float(nn.std() / nn.mean())},
        "cameras": kinds,
        "high_speed_hz": dome.config.timing.high_speed_hz,
        "machine_vision_hz": dome.config.timing.machine_vision_hz,
        "subframes_per_frame": dome.subframes_per_frame,
        "schedule": [{"k": s.index, "t_ms": round(s.time_offset * 1e3, 4), "pattern": s.spec.pattern,
                      "group": s.spec.group, "role": s.spec.role} for s in subframes(dome)],
    }


def _describe(args) -> int:
    info = describe(load_dome(args.preset))
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"{info['name']}: {info['light_units']} light units x {info['leds_per_unit']} LEDs "
          f"({info['leds']}), groups {'/'.join(info['polarization_groups'])}, radius {info['dome_radius_m']} m")
    sp = info["unit_spacing_m"]
    print(f"unit spacing {sp['mean']:.3f} m (min {sp['min']:.3f}, max {sp['max']:.3f}, cv {sp['cv']:.3f})")
    for kind, k in info["cameras"].items():
        print(f"{kind}: {k['count']} x {k['width']}x{k['height']} @ {k['fps']:g} Hz, {k['bit_depth']}-bit, "
              f"fov {k['fov_x_deg']} deg, polarizer {k['polarizer_deg']}")
    print(f"{info['subframes_per_frame']} subframes per 1/{info['machine_vision_hz']:g} s:")
    print(" ".join(f"{s['pattern']}/{s['group']}" for s in info["schedule"]))
    return 0


def _show(args) -> int:
    from .show import dome_figure, timing_figure

    t0 = time.perf_counter()
    dome = load_dome(args.preset)
    prepare_out(args.out, "stage.show", args.force)
    run = RunFolder(args.out, "stage.show", to_dict(dome.config), extra={"preset": str(args.preset)})
    dome_figure(dome, run / "dome.png")
    timing_figure(dome, run / "timing.png")
    write_calibration(dome.cameras, run / "calibration.yml")
    info = describe(dome)
    from ..core.atomic import write_text

    write_text(run / "describe.json", json.dumps(info, indent=1))
    np.savez(run / "leds.npz", position=dome.led_pos, normal=dome.led_normal, group=dome.led_group,
             polarizer_axis=dome.led_pol_axis, unit=dome.led_unit)
    run.finish()
    print(f"wrote {run.path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def register(groups) -> None:
    st = groups["stage"]
    p = st.add_parser("describe", help="counts and key numbers of a dome preset")
    p.add_argument("preset", nargs="?", default="fastage", help="name in scenes/ or a .toml path")
    p.add_argument("--json", action="store_true", help="print the numbers as JSON")
    p.set_defaults(func=_describe)
    p = st.add_parser("show", help="pictures of the dome, its polarizers, cameras and timing")
    p.add_argument("preset", nargs="?", default="fastage", help="name in scenes/ or a .toml path")
    add_out(p)
    p.set_defaults(func=_show)
