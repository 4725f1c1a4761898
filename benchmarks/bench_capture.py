"""Benchmark of the capture renderers (prints numbers; not a test).

(a) naive: one ``mi.render`` per lighting pattern with Mitsuba's own polarization (polarizer
    sheets in front of the lit LEDs, stokes + volpath, a polarized variant) = the reference
    renderer at a given spp;
(b) fast: diffcap.capture.fast, one pass for all patterns (static) or one pass per pattern
    (subframes at their own times).
Both against a high-spp reference render of the same scene (relative RMSE over the pixels fully
covered by the face/sphere, luminance, mono_polarized by default), same machine. The speed
ratio is taken at equal or lower RMSE: the naive spp needed to reach the fast renderer's RMSE
(measured if one of the tried spp reaches it, else extrapolated with RMSE ~ spp^-1/2).

Then the per-frame cost (all views, all subframes) of the capture presets, estimated from
measured per-view pass times.

``--frame PRESET --performer DIR``: instead, WHOLE FRAMES of a capture preset, both LED paths in
one run on the same frame and machine: ``diffcap.capture.dataset.capture`` (the real command's
code: renders, sensor model, EXR and preview writes, frame.json) once with ``led_sampling = "all"``
(the original path) and once with ``led_sampling = --new-sampling`` (default ``"unit"``, the
capture_default preset's path, at ``--new-spp``; with ``--new-visibility time|frame`` once more with
that cached visibility, compared with the shadow rays on the same samples), each into its own
run folder under ``--work``; wall and CPU seconds of each, their ratio; then the relative RMSE of
the written ``radiance`` layers against a high-spp reference (the original exact path,
``--ref-spp``, seed 999) on a sample of the frame's images (hs00 at ``--ref-subframes`` and the
first MV view), luminance, over the pixels fully covered by the face (coverage > 0.999).
``--scaling``: per-pass seconds of the three LED paths against resolution, LED count (dome) and views.

    .venv/bin/python benchmarks/bench_capture.py [--performer DIR] [--width 64] [--quick]
    .venv/bin/python benchmarks/bench_capture.py --frame capture_default --performer DIR [--work DIR]
    .venv/bin/python benchmarks/bench_capture.py --scaling --performer DIR
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np


def _timeit(fn, repeat=3):
    fn()  # warm-up (JIT compile)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out


def rel_rmse(x, ref, m):
    return float(np.sqrt(np.mean((x[m] - ref[m]) ** 2)) / np.mean(ref[m]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--performer", default=None, help="performer run folder (default: a grey sphere)")
    ap.add_argument("--dome", default="fastage_small")
    ap.add_argument("--width", type=int, default=64, help="high-speed camera width in pixels")
    ap.add_argument("--variant", default="mono_polarized", choices=("mono_polarized", "polarized"))
    ap.add_argument("--truth-spp", type=int, default=8192)
    ap.add_argument("--quick", action="store_true", help="fewer spp settings, lower truth spp")
    ap.add_argument("--frame", default=None, metavar="PRESET", help="time whole frames of this capture preset")
    ap.add_argument("--frame-index", type=int, default=0, help="which frame (--frame)")
    ap.add_argument("--new-spp", type=int, default=None, help="spp of the new path (default: the preset's)")
    ap.add_argument("--new-sampling", default="unit", choices=("unit", "interleaved"),
                    help="led_sampling of the new path (--frame)")
    ap.add_argument("--new-visibility", default="rays", choices=("rays", "time", "frame"),
                    help="--frame: also render the new path with this cached visibility, and compare it with rays")
    ap.add_argument("--ref-spp", type=int, default=32, help="spp of the reference (--frame)")
    ap.add_argument("--ref-subframes", default="0,1,3,19", help="hs00 subframes compared with the reference")
    ap.add_argument("--work", default="runs/bench_capture", help="folder for the run folders of --frame")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override of the --frame preset for every path (e.g. views.high_speed_scale=0.0625)")
    ap.add_argument("--scaling", action="store_true", help="pass cost against resolution, LEDs and views")
    args = ap.parse_args(argv)
    if args.frame:
        return whole_frames(args)
    if args.scaling:
        return scaling(args)

    from diffcap.capture.content import content_at, performer_source, sphere_content
    from diffcap.capture.materials import SurfaceMaterial
    from diffcap.core import mitsuba_env
    from diffcap.stage.dome import load_dome
    from diffcap.stage.schedule import subframes

    dome = load_dome(args.dome)
    cam = dome.camera("hs00").scaled(args.width / 4096)
    if args.performer:
        from diffcap.performer.run import PerformerRun

        content = content_at(performer_source(PerformerRun.open(args.performer)), 0.0)
        what = f"head ({args.performer})"
    else:
        content = sphere_content(SurfaceMaterial(albedo=(0.6, 0.45, 0.35), specular=1.0, roughness=0.25))
        what = "sphere r=0.1 m"
    subs = subframes(dome)
    specs = [s.spec for s in subs]
    uniq = list(dict.fromkeys((s.pattern, s.group) for s in specs))
    probe = [s for s in specs if (s.pattern, s.group) in {("full", "lon"), ("gx", "lat"), ("gzc", "lon")}]
    probe = list({(s.pattern, s.group): s for s in probe}.values())
    truth_spp = 4096 if args.quick else args.truth_spp
    print(f"scene: {what}, dome {args.dome} ({dome.n_leds} LEDs), camera hs00 {cam.width}x{cam.height}, "
          f"{len(subs)} subframes / {len(uniq)} distinct conditions; reference variant {args.variant}")

    # ---- fast
    mi = mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer
    from diffcap.capture.reference import luminance

    print(f"fast renderer variant: {mi.variant()}")
    fast = {}
    r = FastRenderer(dome, cam, content, spp=1)
    gt = r.render([], gt=True)["gt"]
    mask = (gt["alpha"] > 0.999) & (gt["part"] >= 1)
    fast_spps = (1, 4, 16) if args.quick else (1, 2, 4, 8, 16)
    for spp in fast_spps:
        r.spp = spp
        t_all, res = _timeit(lambda: r.render(specs))
        t_one, _ = _timeit(lambda: r.render([probe[0]]))
        fast[spp] = (t_all, t_one, {k: luminance(res["diffuse"][k] + res["specular"][k]) for k in
                                    [(s.pattern, s.group) for s in probe]})

    # ---- naive + truth
    mi_p = mitsuba_env.init(args.variant)
    from diffcap.capture.reference import render_reference

    def ref_img(sp, spp, seed):
        out = render_reference(dome, cam, content, sp, spp=spp, seed=seed)["image"]
        return out[..., 0] if out.shape[-1] == 1 else luminance(out)

    def render_only_time(sp, spp):
        """Seconds of mi.render alone on an already loaded scene (naive's lower bound)."""
        from diffcap.capture.content import shape_entries
        from diffcap.stage.scene import build_scene
        from diffcap.stage.schedule import led_intensities

        d = build_scene(dome, cam, led_intensities(dome, sp), shape_entries(content), reference=True,
                        integrator={"type": "stokes", "nested": {"type": "volpath", "max_depth": 2}}, spp=spp)
        scene = mi_p.load_dict(d, optimize=False)
        t, _ = _timeit(lambda: np.asarray(mi_p.render(scene, spp=spp, seed=3)), repeat=2)
        return t

    t0 = time.perf_counter()
    truth = {(s.pattern, s.group): ref_img(s, truth_spp, 12345) for s in probe}
    print(f"truth: reference at {truth_spp} spp ({time.perf_counter() - t0:.1f} s for {len(probe)} patterns)")
    naive = {}
    naive_spps = (16, 64, 256) if args.quick else (16, 64, 256, 1024)
    for spp in naive_spps:
        ts, errs = [], []
        for s in probe:
            t, img = _timeit(lambda: ref_img(s, spp, 1), repeat=1)
            ts.append(t)
            errs.append(rel_rmse(img, truth[(s.pattern, s.group)], mask))
        naive[spp] = (float(np.mean(ts)), float(np.mean(errs)), render_only_time(probe[0], spp))
    # the truth's own noise (it inflates every RMSE below by about this much in quadrature)
    truth_noise = naive[naive_spps[-1]][1] * math.sqrt(naive_spps[-1] / truth_spp)

    print("\n(a) naive mi.render per pattern (reference renderer)")
    print(f"{'spp':>6} {'s/pattern':>10} {'(render only)':>14} {'relRMSE':>8}")
    for spp, (t, e, t_r) in naive.items():
        print(f"{spp:>6} {t:>10.3f} {t_r:>14.3f} {e:>8.4f}")
    print(f"\n(b) fast renderer: {len(subs)} subframes of a frame ({len(uniq)} conditions) in one pass / one condition per pass")
    print(f"{'spp':>6} {'s/pattern(all)':>15} {'s/pattern(1)':>13} {'relRMSE':>8}")
    rows = []
    for spp, (t_all, t_one, imgs) in fast.items():
        e = float(np.mean([rel_rmse(imgs[k], truth[k], mask) for k in imgs]))
        rows.append((spp, t_all / len(subs), t_one, e))
        print(f"{spp:>6} {t_all / len(subs):>15.4f} {t_one:>13.4f} {e:>8.4f}")
    print(f"(truth noise estimate: relRMSE {truth_noise:.4f}; fast errors near it are truth-limited)")

    print("\nspeed ratio at equal or lower RMSE (naive time / fast time, per pattern image):")
    s_n = np.array(list(naive)), np.array([v[1] for v in naive.values()]), np.array([v[2] for v in naive.values()])
    print("  (naive timed by mi.render alone on a loaded scene, its most favourable count; loading a scene per")
    print("   pattern, as the capture has to, adds the difference between the two naive columns above)")
    for spp, t_all, t_one, e in rows:
        ok = [(sp, t) for sp, t, en in zip(*[s_n[0], s_n[2], s_n[1]]) if en <= e]
        e_n = np.sqrt(np.maximum(s_n[1] ** 2 - truth_noise ** 2, 1e-12))  # noise of naive alone
        e_f = math.sqrt(max(e ** 2 - truth_noise ** 2, 1e-12))
        if ok:
            sp, t = ok[0]
            how = f"measured: naive {sp} spp reaches it"
        else:
            sp = float(s_n[0][-1] * (e_n[-1] / e_f) ** 2)
            t = float(s_n[2][-1] * sp / s_n[0][-1])
            how = f"extrapolated: naive needs ~{sp:.0f} spp"
        print(f"  fast {spp:>2} spp (relRMSE {e:.4f}): x{t / t_all:8.1f} (static, all patterns per pass), "
              f"x{t / t_one:7.1f} (one pattern per pass); {how}")

    # ---- per-frame cost of the presets
    mitsuba_env.init("rgb")
    print("\nper-frame cost (all views, all subframes; subframes at their own times), fast renderer:")
    for preset in ("capture_tiny", "capture_default"):
        frame_cost(preset, args.performer, content if not args.performer else None)


def frame_cost(preset, performer_dir, fallback_content):
    """Estimate one frame of a preset from timed passes of one camera of each kind."""
    from diffcap.capture.cli import load_capture_config
    from diffcap.capture.content import content_at, performer_source
    from diffcap.capture.dataset import select_views
    from diffcap.capture.fast import FastRenderer
    from diffcap.stage.dome import load_dome
    from diffcap.stage.schedule import subframes

    cfg = load_capture_config(preset)
    dome = load_dome(cfg.dome)
    mv, hs = select_views(dome, cfg)
    subs = subframes(dome)
    if performer_dir:
        from diffcap.performer.run import PerformerRun

        src = performer_source(PerformerRun.open(performer_dir))
    else:
        src = fallback_content
    c0 = content_at(src, 0.0)
    r = FastRenderer(dome, (hs or mv)[0], c0, spp=cfg.spp)
    t_hs = t_mv = t_gt = t_upd = 0.0
    t_hs_all = 0.0
    if hs:
        r.camera = hs[0]
        t_hs, _ = _timeit(lambda: r.render([subs[1].spec]), repeat=2)
        t_hs_all, _ = _timeit(lambda: r.render([s.spec for s in subs]), repeat=1)
        t_gt, _ = _timeit(lambda: r.render([], gt=True), repeat=2)
    if mv:
        r.camera = mv[0]
        t_mv, _ = _timeit(lambda: r.render([subs[0].spec]), repeat=2)
    if performer_dir:
        ts = []
        for k in range(4):
            t = time.perf_counter()
            r.set_content(content_at(src, (k + 1) / 912))
            ts.append(time.perf_counter() - t)
        t_upd = float(np.median(ts))
    n = len(subs)
    total = n * (t_upd + len(hs) * t_hs) + len(mv) * t_mv + (len(hs) + len(mv)) * t_gt
    static = len(hs) * t_hs_all + len(mv) * t_mv + (len(hs) + len(mv)) * t_gt  # one pass per view
    print(f"  {preset}: {len(hs)} HS {hs[0].width if hs else 0}x{hs[0].height if hs else 0}, {len(mv)} MV "
          f"{mv[0].width if mv else 0}x{mv[0].height if mv else 0}, {cfg.spp} spp, {dome.n_leds} LEDs: "
          f"HS pass {t_hs:.3f} s (all {n} subframes: {t_hs_all:.3f} s), MV pass {t_mv:.3f} s, GT pass {t_gt:.3f} s, scene update {t_upd:.3f} s "
          f"-> ~{total:.1f} s per frame with motion ({n} x (update + {len(hs)} HS) + {len(mv)} MV + GT), "
          f"static mode ~{static:.1f} s (estimated from per-view timings)")


def _cpu_wall(fn):
    """(wall s, CPU s of this process over all threads, result) of one call."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t, time.process_time() - c, out


def job_views(cfg):
    """The cameras a capture config renders (machine-vision, then high-speed)."""
    from diffcap.capture.dataset import select_views
    from diffcap.stage.dome import load_dome

    mv, hs = select_views(load_dome(cfg.dome), cfg)
    return list(mv) + list(hs)


def whole_frames(args):
    """Whole frames of a preset by the capture code, original LED path vs unit sampling (see module doc)."""
    import dataclasses
    import shutil
    from pathlib import Path

    from diffcap.capture.cli import load_capture_config
    from diffcap.capture.content import content_at, performer_source
    from diffcap.capture.dataset import CaptureJob, capture
    from diffcap.core import exr, mitsuba_env
    from diffcap.core.frames import frame_dir

    if not args.performer:
        raise SystemExit("--frame needs --performer DIR (a performer run folder)")
    cfg_old = dataclasses.replace(load_capture_config(args.frame, args.set), led_sampling="all")
    if cfg_old.renderer != "fast" or cfg_old.subsurface.enabled:
        raise SystemExit("--frame compares the fast renderer's LED paths: a preset with renderer = 'fast', no subsurface")
    cfg_new = dataclasses.replace(cfg_old, led_sampling=args.new_sampling, spp=args.new_spp or cfg_old.spp)
    f = args.frame_index
    work = Path(args.work)
    out = {}
    new = args.new_sampling
    paths = [("all", cfg_old), (new, cfg_new)]
    if args.new_visibility != "rays":   # the new path again with cached visibility
        paths.append((f"{new}+{args.new_visibility}", dataclasses.replace(cfg_new, visibility=args.new_visibility)))
    for name, cfg in paths[1:] + paths[:1]:   # the new paths first (a failure shows early)
        d = work / f"{args.frame}_{name}_spp{cfg.spp}"
        if d.exists():
            shutil.rmtree(d)
        wall, cpu, _ = _cpu_wall(lambda: capture(cfg, args.performer, d, [f]))
        out[name] = (wall, cpu, d)
        print(f"{args.frame} {' '.join(args.set)} frame {f}, led_sampling={cfg.led_sampling}, visibility={cfg.visibility}, "
              f"{cfg.spp} spp, static={cfg.static}, {len(job_views(cfg))} views: "
              f"{wall:.1f} s wall, {cpu:.1f} s CPU (whole frame by diffcap.capture.dataset.capture)", flush=True)
    w0, c0, d0 = out["all"]
    for name, _ in paths[1:]:
        w1, c1, _ = out[name]
        print(f"speed-up of the whole frame, {name}: x{w0 / w1:.1f} wall, x{c0 / c1:.1f} CPU (same run, same machine)")

    # ---- error of both against a high-spp reference of the original path
    mi = mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer, spec_key
    from diffcap.capture.reference import luminance

    from diffcap.capture.layout import mv_rel, subframe_rel, truth_rel

    job = CaptureJob(cfg_old, args.performer, d0)
    src = performer_source(job.run, maps=job.run.maps(job._maps_frame(f)))
    start = job.frame_start(f)
    hs = next((c for c in job.hs if c.name == "hs00"), job.hs[0] if job.hs else None)
    checks = []
    if hs is not None:
        for k in (int(x) for x in args.ref_subframes.split(",")):
            s = job.subs[k]
            checks.append((hs, s, truth_rel(subframe_rel(hs.name, s.name)), start if cfg_old.static else start + s.time_offset))
    if job.mv:
        s = job.subs[job.dome.config.timing.machine_vision_slot]
        checks.append((job.mv[0], s, truth_rel(mv_rel(job.mv[0].name)), start if cfg_old.static else start + s.time_offset))
    errs = {name: [] for name, _ in paths}
    t_ref = time.perf_counter()
    for cam, s, rel, t in checks:
        r = FastRenderer(job.dome, cam, content_at(src, t), spp=args.ref_spp, seed=999, compact=True)
        res = r.render([s.spec], gt=True)
        k = spec_key(s.spec)
        ref = luminance(res["diffuse"][k] + res["specular"][k])
        m = res["gt"]["alpha"] > 0.999
        row, imgs = [], {}
        for name, _ in paths:
            imgs[name] = luminance(exr.read_layers(frame_dir(out[name][2], f) / rel, ["radiance"])["radiance"])
            e = rel_rmse(imgs[name], ref, m)
            errs[name].append(e)
            row.append(f"{name} {e:.4f}")
        if len(paths) > 2:   # cached against per-subframe visibility: the same samples, shadow rays
            row.append(f"{paths[2][0]} vs {new} (rays) {rel_rmse(imgs[paths[2][0]], imgs[new], m):.4f}")
        print(f"  relRMSE vs reference ({args.ref_spp} spp), {rel}: " + ", ".join(row), flush=True)
    print(f"  (reference renders: {time.perf_counter() - t_ref:.1f} s)")
    e0 = float(np.mean(errs["all"]))
    for name, _ in paths[1:]:
        e1 = float(np.mean(errs[name]))
        print(f"mean relRMSE: original {e0:.4f}, {name} {e1:.4f} -> {'equal or lower' if e1 <= e0 else 'HIGHER'}; "
              f"whole-frame speed-up x{w0 / out[name][0]:.1f} wall, x{c0 / out[name][1]:.1f} CPU")
    return 0


PATHS = ({}, {"led_sampling": "unit"}, {"led_sampling": "interleaved"})


def scaling(args):
    """Seconds of one fast pass (one pattern, hs00) for the three LED paths against size, dome and views;
    with a performer, the per-subframe cost that no LED path changes: its mesh at a new time and the
    scene update (BVH rebuild)."""
    from diffcap.capture.content import content_at, performer_source, sphere_content
    from diffcap.capture.materials import SurfaceMaterial
    from diffcap.core import mitsuba_env
    from diffcap.stage.dome import load_dome
    from diffcap.stage.schedule import subframes

    mitsuba_env.init("rgb")
    from diffcap.capture.fast import FastRenderer

    if args.performer:
        from diffcap.performer.run import PerformerRun

        src = performer_source(PerformerRun.open(args.performer))
        content = content_at(src, 0.0)
        r = FastRenderer(load_dome("fastage"), load_dome("fastage").camera("hs00").scaled(args.width / 4096), content)
        content_at(src, 1 / 912)
        t_c, c_c, cs = _cpu_wall(lambda: [content_at(src, k / 912) for k in range(2, 10)])
        t_u, c_u, _ = _cpu_wall(lambda: [r.set_content(c) for c in cs])
        print(f"per subframe time: the performer's mesh {t_c / 8:.3f} s wall / {c_c / 8:.3f} s CPU, the scene update "
              f"{t_u / 8:.3f} s wall / {c_u / 8:.3f} s CPU (mean of 8)")
    else:
        content = sphere_content(SurfaceMaterial(albedo=(0.6, 0.45, 0.35), specular=1.0, roughness=0.25))
    print("one pass of hs00, pattern full/both, 4 spp, after a warm-up pass: wall seconds, original / unit / "
          "interleaved / ratio original:interleaved")
    for dome_name in ("fastage_small", "fastage"):
        dome = load_dome(dome_name)
        spec = subframes(dome)[0].spec
        for width in (args.width, 2 * args.width, 4 * args.width):
            cam = dome.camera("hs00").scaled(width / 4096)
            ts, cpus = [], []
            for kw in PATHS:
                r = FastRenderer(dome, cam, content, spp=4, **kw)
                r.render([spec])  # warm-up (compile)
                t, c, _ = _cpu_wall(lambda: r.render([spec]))
                ts.append(t)
                cpus.append(c)
            print(f"  {dome_name} ({dome.n_leds} LEDs) {cam.width}x{cam.height}: {ts[0]:.3f} / {ts[1]:.3f} / "
                  f"{ts[2]:.3f} / x{ts[0] / ts[2]:.1f} (CPU s: {cpus[0]:.3f} / {cpus[1]:.3f} / {cpus[2]:.3f} / "
                  f"x{cpus[0] / cpus[2]:.1f})", flush=True)
    dome = load_dome("fastage")
    spec = subframes(dome)[0].spec
    cams = [dome.camera(n).scaled(2 * args.width / 4096) for n in ("hs00", "hs01", "hs02")]
    for nv in (1, 3):
        ts = []
        for kw in PATHS:
            r = FastRenderer(dome, cams[0], content, spp=4, **kw)

            def views():
                for c in cams[:nv]:
                    r.camera = c
                    r.render([spec])
            t, _ = _timeit(views, repeat=1)
            ts.append(t)
        print(f"  fastage, {nv} HS view(s) at {cams[0].width} wide: {ts[0]:.3f} / {ts[1]:.3f} / {ts[2]:.3f} / "
              f"x{ts[0] / ts[2]:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    main()
