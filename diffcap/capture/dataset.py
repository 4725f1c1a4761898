"""The rendered capture on disk: layout, resumable writer, checker (docs/CAPTURE_LAYOUT.md).

Every file is written atomically; a frame is complete once its ``frame.json`` (written last,
listing each of the frame's files with its SHA-256) exists and matches. A rerun skips complete
frames and re-renders the others from scratch; rendering and sensor noise depend only on the
seed, the frame, the camera and the subframe, so an interrupted-and-resumed dataset is
byte-identical to an uninterrupted one (``manifest.json`` differs only in its timestamps).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..core import exr
from ..core.atomic import clean_temporaries, write_text
from ..core.config import dump_toml, load_toml, to_dict
from ..core.errors import ConfigError, InputError
from ..core.frames import frame_dir
from ..core.preview import colormap8, linear_to_srgb8, normals_to_rgb8, titled_grid, write_png
from ..core.runfolder import RunFolder, config_mismatch, progress, sha256_file, will_replace
from ..stage.cameras import read_calibration, write_calibration
from ..stage.schedule import subframes as schedule_subframes
from . import camera_model
from .config import CaptureConfig
from .layout import RECORDED, mv_rel, subframe_rel, truth_rel

FORMAT = "diffcap.capture/2"
FORMAT_1 = "diffcap.capture/1"
"""The format before the truth layers moved to ``truth/`` (every layer in the recorded file): read and
checked, not resumed."""
GT_COMPONENTS = {"alpha": None, "albedo": "RGB", "specular": None, "roughness": None, "normal": "XYZ",
                 "geo_normal": "XYZ", "position": "XYZ", "uv": "UV", "depth": None, "part": None}


def select_views(dome, cfg: CaptureConfig):
    """(machine-vision cameras, high-speed cameras), scaled as configured."""
    def pick(kind, names, scale):
        cams = dome.cameras_of(kind)
        if names is not None:
            have = {c.name: c for c in cams}
            bad = [n for n in names if n not in have]
            if bad:
                raise ConfigError(f"views: unknown {kind} camera(s) {', '.join(bad)} (have {', '.join(have)})")
            cams = [have[n] for n in names]
        return [c.scaled(scale) if scale != 1.0 else c for c in cams]

    v = cfg.views
    return (pick("machine_vision", v.machine_vision, v.machine_vision_scale),
            pick("high_speed", v.high_speed, v.high_speed_scale))


def schedule_json(dome) -> list[dict]:
    """The schedule as stored in ``schedule.json``."""
    return [{"k": s.index, "name": s.name, "time_offset_s": s.time_offset, "pattern": s.spec.pattern,
             "group": s.spec.group, "role": s.spec.role} for s in schedule_subframes(dome)]


# ----------------------------------------------------------------------------- writing
class _FrameWriter:
    def __init__(self, root: Path, f: int):
        self.root, self.f = root, f
        self.dir = frame_dir(root, f)
        self.files: dict[str, str] = {}

    def exr(self, rel: str, layers: dict, components=None, metadata=None, compression: str = "zip"):
        p = self.dir / rel
        exr.write_exr(p, layers, components=components, metadata=metadata, compression=compression)
        self.files[rel] = sha256_file(p)

    def png(self, rel: str, img8: np.ndarray):
        p = self.dir / rel
        write_png(p, img8)
        self.files[rel] = sha256_file(p)

    def finish(self, info: dict):
        info = dict(info, files=dict(sorted(self.files.items())))
        write_text(self.dir / "frame.json", json.dumps(info, indent=1, sort_keys=True))


def frame_complete(root: str | os.PathLike, f: int) -> bool:
    """True if frame f's ``frame.json`` exists and every file it lists has its checksum."""
    d = frame_dir(root, f)
    try:
        info = json.loads((d / "frame.json").read_text())
    except (OSError, ValueError):
        return False
    for rel, sha in info.get("files", {}).items():
        p = d / rel
        if not p.is_file() or sha256_file(p) != sha:
            return False
    return True


def _truth_layers(dif, spe, components: bool) -> dict:
    layers = {"radiance": dif + spe}
    if components:
        layers["diffuse"], layers["specular"] = dif, spe
    return layers


def _gt_layers(gt: dict) -> tuple[dict, dict]:
    layers = {k: gt[k] for k in GT_COMPONENTS}
    comps = {k: c for k, c in GT_COMPONENTS.items() if c}
    return layers, comps


def _preview_exposure(cfg: CaptureConfig) -> float:
    return 2.0 / cfg.sensor.saturation_radiance


class CaptureJob:
    """Renders frames of one capture into ``out`` (see module docstring)."""

    def __init__(self, cfg: CaptureConfig, performer_dir: str | os.PathLike, out: str | os.PathLike):
        from ..performer.run import PerformerRun
        from ..stage.dome import load_dome

        self.cfg = cfg
        self.dome = load_dome(cfg.dome)
        self.mv, self.hs = select_views(self.dome, cfg)
        if cfg.renderer == "reference":
            for c in list(self.mv) + list(self.hs):
                if abs(c.K[0, 0] - c.K[1, 1]) > 1e-6 * c.K[0, 0]:
                    raise ConfigError(f"views: {c.name} scaled to {c.width}x{c.height} has non-square pixels "
                                      f"(fx {c.K[0, 0]:.3f} != fy {c.K[1, 1]:.3f}); the reference renderer needs "
                                      f"square pixels: pick a *_scale that divides the sensor size evenly")
        self.run = PerformerRun.open(performer_dir)
        self.performer_dir = Path(performer_dir).resolve()
        self.root = Path(out)
        self.subs = schedule_subframes(self.dome)

    def frame_start(self, f: int) -> float:
        return f * self.dome.frame_period

    def check_frames(self, frames) -> None:
        last_t = (self.run.n_frames - 1) / self.run.fps
        for f in frames:
            t_end = self.frame_start(f) + (0 if self.cfg.static else self.subs[-1].time_offset)
            if f < 0 or t_end > last_t + 1e-9:
                raise InputError(f"frame {f}: its subframes reach t = {t_end:.4f} s but the performer "
                                 f"{self.performer_dir} ends at {last_t:.4f} s ({self.run.n_frames} frames)")

    def write_static(self) -> None:
        """calibration.yml, schedule.json, dome.toml, performer.json (idempotent, deterministic)."""
        write_calibration(list(self.mv) + list(self.hs), self.root / "calibration.yml")
        write_text(self.root / "schedule.json", json.dumps(schedule_json(self.dome), indent=1))
        dump_toml(self.root / "dome.toml", to_dict(self.dome.config))
        ref = {"format": FORMAT, "performer_dir": str(self.performer_dir),
               "performer_json_sha256": sha256_file(self.performer_dir / "performer.json"),
               "performer_frames_dir": "frames (per frame: maps.exr, geometry.exr, frame.json)",
               "n_frames": self.run.n_frames, "fps": self.run.fps}
        write_text(self.root / "performer.json", json.dumps(ref, indent=1, sort_keys=True))

    def _maps_frame(self, f: int) -> int:
        return int(min(self.run.n_frames - 1, round(self.frame_start(f) * self.run.fps)))

    def camera_names(self) -> list[str]:
        """Every camera of the capture (machine-vision first), in calibration order."""
        return [c.name for c in list(self.mv) + list(self.hs)]

    def render_frame(self, f: int, bar=None) -> None:
        """Render and write every file of frame f, ``frame.json`` last."""
        self.finish_frame(f, self.render_cameras(f, self.camera_names(), bar))

    def finish_frame(self, f: int, files: dict[str, str]) -> None:
        """Write frame f's ``frame.json`` (it marks the frame complete) listing ``files`` (rel -> SHA-256)."""
        w = _FrameWriter(self.root, f)
        w.files = dict(files)
        w.finish({"format": FORMAT, "frame": f, "time_s": self.frame_start(f),
                  "performer_maps_frame": self._maps_frame(f), "renderer": self.cfg.renderer,
                  "static": self.cfg.static})

    def render_cameras(self, f: int, names, bar=None) -> dict[str, str]:
        """Render and write frame f's files of the cameras ``names``; returns their {rel: SHA-256}.

        A camera's images depend only on (seed, frame, camera, subframe), not on which other
        cameras one call renders, so cameras may be rendered in separate processes
        (:func:`capture` with ``ray``) and give the bytes one process gives.
        """
        from .content import performer_source

        cfg = self.cfg
        names = set(names)
        mv = [c for c in self.mv if c.name in names]
        hs = [c for c in self.hs if c.name in names]
        src = performer_source(self.run, maps=self.run.maps(self._maps_frame(f)))
        start = self.frame_start(f)
        w = _FrameWriter(self.root, f)
        if cfg.renderer == "fast" and cfg.led_sampling != "all":
            # the ground truth from the same samples as the images of the frame's start time (one pass less per view)
            hs_img, mv_img, gt = self._render_fast(src, start, bar, mv, hs, with_gt=True)
        else:
            gt = self._render_gt(src, start, mv + hs)
            if cfg.renderer == "fast":
                hs_img, mv_img = self._render_fast(src, start, bar, mv, hs)
            else:
                hs_img, mv_img = self._render_reference(src, start, bar, mv, hs)
        cam_index = {c.name: i for i, c in enumerate(list(self.mv) + list(self.hs))}
        mv_slot = self.dome.config.timing.machine_vision_slot
        exposure = _preview_exposure(cfg)
        for cam in mv:
            dif, spe = mv_img[cam.name]
            rec = camera_model.record(dif + spe, cam, cfg.sensor, (cfg.seed, f, cam_index[cam.name], mv_slot))
            meta = {"frame": f, "time_s": start + self.subs[mv_slot].time_offset, "pattern": "full", "group": "both",
                    "analyzer_deg": None, **camera_model.metadata(cam, cfg.sensor)}
            w.exr(mv_rel(cam.name), {RECORDED: rec}, metadata=meta, compression=cfg.recorded_compression)
            w.exr(truth_rel(mv_rel(cam.name)), _truth_layers(dif, spe, cfg.components), metadata=meta)
            if cfg.previews:
                w.png(f"previews/{cam.name}.png", linear_to_srgb8(rec, exposure))
        for cam in hs:
            thumbs = []
            for s in self.subs:
                dif, spe = hs_img[(cam.name, s.index)]
                rec = camera_model.record(dif + spe, cam, cfg.sensor, (cfg.seed, f, cam_index[cam.name], s.index))
                t = start if cfg.static else start + s.time_offset
                meta = {"frame": f, "k": s.index, "time_s": t, "pattern": s.spec.pattern, "group": s.spec.group,
                        "role": s.spec.role, "analyzer_deg": cam.polarizer_deg, **camera_model.metadata(cam, cfg.sensor)}
                w.exr(subframe_rel(cam.name, s.name), {RECORDED: rec}, metadata=meta,
                      compression=cfg.recorded_compression)
                w.exr(truth_rel(subframe_rel(cam.name, s.name)), _truth_layers(dif, spe, cfg.components), metadata=meta)
                thumbs.append(linear_to_srgb8(rec, exposure))
            if cfg.previews:
                ana = "no analyzer" if cam.polarizer_deg is None else f"analyzer at {cam.polarizer_deg:g} deg"
                w.png(f"previews/{cam.name}_subframes.png", titled_grid(
                    thumbs, 10, [""] * 10, [""], f"{cam.name}, frame {f}: the {len(thumbs)} recorded subframes, "
                    f"each labelled slot_pattern_group ({ana}; sRGB, exposure x{exposure:g})",
                    min_side=96, tile_titles=[s.name for s in self.subs]))
        for cam in mv + hs:
            layers, comps = _gt_layers(gt[cam.name])
            w.exr(f"gt/{cam.name}.exr", layers, components=comps,
                  metadata={"frame": f, "time_s": start, "camera": cam.name,
                            "depth": "z along the optical axis, metres", "frame_of_vectors": "world"})
            if cfg.previews:
                g = gt[cam.name]
                m = g["alpha"] > 0
                d = g["depth"]
                lo, hi = (float(d[m].min()), float(d[m].max())) if m.any() else (0.0, 1.0)
                dep = colormap8(d, lo, hi)
                dep[~m] = 0
                w.png(f"previews/gt_{cam.name}.png", titled_grid(
                    [linear_to_srgb8(g["albedo"]), normals_to_rgb8(g["normal"], g["alpha"]), dep], 3,
                    ["diffuse albedo (sRGB)", "shading normal (world xyz -> rgb)", f"depth {lo:.3f}-{hi:.3f} m"],
                    [""], f"{cam.name}, frame {f}: rendered truth (validation only)", min_side=96))
        return w.files

    def _render_gt(self, src, start, cams):
        from ..core import mitsuba_env
        from .content import content_at
        from .fast import FastRenderer

        mitsuba_env.init("rgb")
        c = content_at(src, start)
        out = {}
        r = None
        for cam in cams:
            if r is None:
                r = FastRenderer(self.dome, cam, c, spp=self.cfg.spp, seed=self.cfg.seed,
                                 compact=self.cfg.led_sampling != "all")
            r.camera = cam
            out[cam.name] = r.render([], gt=True)["gt"]
        return out

    def _times(self, start):
        by_t: dict[float, list] = {}
        for s in self.subs:
            by_t.setdefault(start if self.cfg.static else start + s.time_offset, []).append(s)
        return by_t

    def _render_fast(self, src, start, bar, mv, hs, with_gt=False):
        """The fast renderer's images of the cameras; ``with_gt``: also their ground-truth buffers at the
        frame's start time, from the passes of that time (a GT-only pass for a camera with none)."""
        from ..core import mitsuba_env
        from .content import content_at
        from .fast import FastRenderer, spec_key

        mitsuba_env.init("rgb")
        cfg = self.cfg
        mv_slot = self.dome.config.timing.machine_vision_slot
        r = None
        hs_img, mv_img, gt = {}, {}, {}
        times = self._times(start)
        if cfg.visibility == "frame":
            # one visibility cache for the frame, from its middle subframe's scene
            mid = start if cfg.static else start + self.subs[len(self.subs) // 2].time_offset
            r = FastRenderer(self.dome, (hs or mv)[0], content_at(src, mid), spp=cfg.spp, seed=cfg.seed,
                             led_sampling=cfg.led_sampling, split=cfg.led_split)
            r.cache_visibility()
        for t, group in times.items():
            c = content_at(src, t)
            if r is None:
                r = FastRenderer(self.dome, (hs or mv)[0], c, spp=cfg.spp, seed=cfg.seed,
                                 led_sampling=cfg.led_sampling, split=cfg.led_split)
            else:
                r.set_content(c)
            if cfg.visibility == "time":
                r.cache_visibility()
            first = with_gt and t == start
            want = cfg.subsurface.enabled or first
            for cam in hs:
                r.camera = cam
                res = r.render([s.spec for s in group], gt=want)
                if first:
                    gt[cam.name] = res["gt"]
                res = self._subsurface(res, cam)
                for s in group:
                    k = spec_key(s.spec)
                    hs_img[(cam.name, s.index)] = (res["diffuse"][k], res["specular"][k])
            mv_here = any(s.index == mv_slot for s in group)
            for cam in mv:
                r.camera = cam
                if mv_here:
                    spec = self.subs[mv_slot].spec
                    res = r.render([spec], gt=want)
                    if first:
                        gt[cam.name] = res["gt"]
                    res = self._subsurface(res, cam)
                    mv_img[cam.name] = (res["diffuse"][spec_key(spec)], res["specular"][spec_key(spec)])
                elif first:
                    gt[cam.name] = r.render([], gt=True)["gt"]
            if bar is not None:
                bar.update(len(group))
        return (hs_img, mv_img, gt) if with_gt else (hs_img, mv_img)

    def _subsurface(self, res: dict, cam) -> dict:
        """With ``[subsurface] enabled``: the skin's diffuse light of a fast render diffused in screen space
        (the render's own albedo, depth and part buffers, same samples); otherwise ``res`` unchanged."""
        sss = self.cfg.subsurface
        if not sss.enabled:
            return res
        from .subsurface import screen_space_diffusion

        g = res["gt"]
        skin = (g["part"] == 1) & (g["alpha"] > 0.5)  # the performer's first shape is its skin (as diffcap validate reads it)
        mpp = float(np.median(g["depth"][skin])) / float(cam.K[0, 0]) if skin.any() else 1.0
        dif = {k: screen_space_diffusion(v, g["albedo"], skin, mpp, sss) for k, v in res["diffuse"].items()}
        return {**res, "diffuse": dif}

    def _render_reference(self, src, start, bar, mv, hs):
        from ..core import mitsuba_env
        from .content import content_at
        from .reference import render_reference

        mitsuba_env.init("polarized")
        cfg = self.cfg
        mv_slot = self.dome.config.timing.machine_vision_slot

        def one(cam, c, spec, k):
            kw = dict(spp=cfg.reference_spp, seed=cfg.seed * 1000 + k, max_depth=cfg.reference_max_depth)
            if cfg.components:
                dif = render_reference(self.dome, cam, c, spec, components="diffuse", **kw)["image"]
                spe = render_reference(self.dome, cam, c, spec, components="specular", **kw)["image"]
            else:
                dif = render_reference(self.dome, cam, c, spec, **kw)["image"]
                spe = np.zeros_like(dif)
            return dif.astype(np.float32), spe.astype(np.float32)

        hs_img, mv_img = {}, {}
        for t, group in self._times(start).items():
            c = content_at(src, t)
            for cam in hs:
                for s in group:
                    hs_img[(cam.name, s.index)] = one(cam, c, s.spec, s.index)
            if any(s.index == mv_slot for s in group):
                for cam in mv:
                    mv_img[cam.name] = one(cam, c, self.subs[mv_slot].spec, mv_slot)
            if bar is not None:
                bar.update(len(group))
        return hs_img, mv_img


def _previous_frames(root: Path) -> list[int]:
    try:
        return [int(f) for f in json.loads((root / "manifest.json").read_text()).get("frames", [])]
    except (OSError, ValueError, TypeError):
        return []


_JOBS: dict[tuple, CaptureJob] = {}
"""per worker process: the CaptureJob of each capture it renders (built once, reused by its tasks)"""


def _render_view(item) -> tuple[int, dict[str, str]]:
    """A Ray task: render and write frame f of one camera; returns (f, {rel: SHA-256})."""
    cfg, performer_dir, out, f, name = item
    key = (out, performer_dir, repr(cfg))
    job = _JOBS.get(key)
    if job is None:
        _JOBS.clear()
        job = _JOBS[key] = CaptureJob(cfg, performer_dir, out)
    return f, job.render_cameras(f, [name])


def _render_on_ray(job: CaptureJob, todo: list[int], ray: str, ray_cpus: int) -> None:
    """Frames x cameras as Ray tasks; each frame's ``frame.json`` once its last camera is back."""
    from ..core.raytasks import map_tasks

    names = job.camera_names()
    items = [(job.cfg, str(job.performer_dir), str(job.root.resolve()), f, n) for f in todo for n in names]
    files: dict[int, dict[str, str]] = {f: {} for f in todo}
    left = {f: len(names) for f in todo}
    with progress(total=len(items), desc=f"capture {job.root.name} (ray)", unit="view") as bar:
        def done(_item, result):
            f, fl = result
            files[f].update(fl)
            left[f] -= 1
            if left[f] == 0:
                job.finish_frame(f, files[f])
            bar.update(1)

        map_tasks(_render_view, items, address=ray, num_cpus=ray_cpus, on_result=done)


def _format_of(root: Path) -> str | None:
    """The ``format`` of a capture folder's manifest (None without a readable one)."""
    try:
        return json.loads((root / "manifest.json").read_text()).get("format")
    except (OSError, ValueError, AttributeError):
        return None


def capture(cfg: CaptureConfig, performer_dir, out, frames=None, *, extra=None, ray: str | None = None,
            ray_cpus: int = 1) -> RunFolder:
    """Render (or resume) a capture: frames ``frames`` (iterable of ints; default ``range(cfg.frames)``).

    ``ray``: None renders here; ``"local"`` or a cluster address farms frames x cameras out as
    Ray tasks of ``ray_cpus`` CPUs (:mod:`diffcap.core.raytasks`); the folder is the same bytes.
    """
    root = Path(out)
    cfg_dict = to_dict(cfg)
    if _format_of(root) == FORMAT_1:
        raise ConfigError(f"{root}: a capture of format {FORMAT_1!r} (its truth layers inside the recorded files); "
                          "it is read and checked, not resumed: use a new --out")
    what = config_mismatch(root, cfg_dict)  # "" for a folder not made yet
    if what:
        raise ConfigError(f"{root}: holds a capture with {what}; use a new --out to render this one")
    job = CaptureJob(cfg, performer_dir, root)
    frames = list(frames if frames is not None else range(cfg.frames))
    job.check_frames(frames)
    if ray is not None:  # before anything is written
        from ..core.raytasks import connect

        connect(ray)
    if root.exists():
        clean_temporaries(root)
    all_frames = sorted(set(frames) | set([] if will_replace(root) else _previous_frames(root)))
    run = RunFolder(root, "synth.capture", cfg_dict, seed=cfg.seed, resumable=True,
                    inputs={"performer": job.performer_dir / "performer.json"},
                    extra={"format": FORMAT, "frames": all_frames, **(extra or {})})
    job.write_static()
    todo = [f for f in frames if not frame_complete(root, f)]
    if ray is not None:
        _render_on_ray(job, todo, ray, ray_cpus)
    else:
        with progress(total=len(todo) * len(job.subs), desc=f"capture {root.name}", unit="subframe") as bar:
            for f in todo:
                job.render_frame(f, bar)
    run.finish()
    return run


# ----------------------------------------------------------------------------- checking
def check(root: str | os.PathLike) -> list[str]:
    """Problems of a capture folder (empty list: it is complete and intact)."""
    root = Path(root)
    probs: list[str] = []
    if not root.is_dir():
        return [f"{root}: not a folder"]
    try:
        man = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError) as exc:
        return [f"{root / 'manifest.json'}: missing or unreadable ({exc})"]
    fmt = man.get("format")
    if fmt not in (FORMAT, FORMAT_1):
        probs.append(f"{root / 'manifest.json'}: format {fmt!r}, expected {FORMAT!r} (or {FORMAT_1!r})")
    split = fmt != FORMAT_1  # format 2: the truth layers in truth/, beside the recorded files
    try:
        components = bool(load_toml(root / "config.toml").get("components", True))
    except (OSError, ValueError, ConfigError, InputError):
        components = True  # config.toml is checked through the manifest's outputs below
    if man.get("status") != "complete":
        probs.append(f"{root}: capture not complete (status {man.get('status')!r}); rerun the same command to resume")
    try:
        cams = {c.name: c for c in read_calibration(root / "calibration.yml")}
    except InputError as exc:
        probs.append(str(exc))
        cams = {}
    try:
        sched = json.loads((root / "schedule.json").read_text())
    except (OSError, ValueError) as exc:
        probs.append(f"{root / 'schedule.json'}: missing or unreadable ({exc})")
        sched = []
    for f in man.get("frames", []):
        d = frame_dir(root, f)
        try:
            info = json.loads((d / "frame.json").read_text())
        except (OSError, ValueError):
            probs.append(f"{d / 'frame.json'}: missing or unreadable (frame {f} incomplete)")
            continue
        files = info.get("files", {})
        for rel, sha in sorted(files.items()):
            p = d / rel
            if not p.is_file():
                probs.append(f"{p}: missing")
                continue
            if sha256_file(p) != sha:
                probs.append(f"{p}: checksum mismatch (corrupt or modified)")
                continue
            if p.suffix == ".exr":
                probs.extend(_check_exr(p, rel, cams, split, components))
        images = [subframe_rel(c, s["name"]) for c, cam in cams.items() if cam.kind == "high_speed" for s in sched]
        images += [mv_rel(c) for c, cam in cams.items() if cam.kind == "machine_vision"]
        for rel in images:
            for r in (rel, truth_rel(rel)) if split else (rel,):  # the recorded image (and its rendered truth)
                if r not in files:
                    probs.append(f"{d / r}: missing from frame.json")
    outputs = man.get("outputs") or {}
    for rel, sha in sorted(outputs.items()):
        p = root / rel
        if rel.startswith("frames/"):
            continue  # checked above through frame.json (same files)
        if not p.is_file():
            probs.append(f"{p}: missing")
        elif sha256_file(p) != sha:
            probs.append(f"{p}: checksum mismatch (corrupt or modified)")
    return probs


def _check_exr(p: Path, rel: str, cams: dict, split: bool = True, components: bool = True) -> list[str]:
    """Problems of one EXR of a frame: its camera, its size and its layers. ``split``: format 2 (a
    recorded file holds ``rgb`` alone, its ``truth/`` twin the truth layers); else format 1 (the
    recorded file holds both)."""
    parts = rel.split("/")
    truth = parts[0] == "truth"
    if truth:
        parts = parts[1:]
    cam_name = parts[1] if parts[0] == "hs" else Path(parts[-1]).stem
    try:
        ch = exr.read_exr(p)
    except InputError as exc:
        return [str(exc)]
    cam = cams.get(cam_name)
    if cam is None:
        return [f"{p}: camera {cam_name!r} not in calibration.yml"]
    shape = next(iter(ch.values())).shape
    if shape != (cam.height, cam.width):
        return [f"{p}: {shape[1]}x{shape[0]} pixels, calibration says {cam.width}x{cam.height}"]
    have = {c.split(".")[0] for c in ch}
    truth_need = ("radiance", "diffuse", "specular") if components else ("radiance",)
    if parts[0] == "gt":
        need = ("alpha", "depth", "normal")
    elif truth:
        need = truth_need
    else:
        need = (RECORDED,) if split else (RECORDED, "radiance")
    missing = [n for n in need if n not in have]
    if missing:
        return [f"{p}: missing layer(s) {', '.join(missing)}"]
    extra = sorted(have - {RECORDED}) if split and parts[0] != "gt" and not truth else []
    return [f"{p}: holds {', '.join(extra)} beside the recorded {RECORDED!r} (their place is {truth_rel(rel)})"] if extra else []
