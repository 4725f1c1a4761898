"""``diffcap synth performer``: write a performer run folder (layout in :mod:`.run`)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core import preview
from ..core.frames import frame_dir
from ..core.runfolder import RunFolder, progress
from ..core.structures import PBRMaps
from .arkit_csv import model_sides, read_csv
from .config import PerformerConfig
from .facemodel import FACE_UV_BOX, load_face_model, model_key, resolve_model_path
from .geomap import geometry_map
from .performance import Performance
from .render import shaded
from .run import FORMAT, write_geometry, write_json, write_maps, write_mesh_ply
from .script import generate_script
from .textures import neutral_textures
from .wrinkles import dynamic_maps, wrinkle_fields


def _geomap_box(model, cfg: PerformerConfig):
    return FACE_UV_BOX if (cfg.geomap_region == "face" and model.name == "ict") else (0.0, 0.0, 1.0, 1.0)


def _geomap_parts(model, cfg: PerformerConfig):
    return ("face",) if (cfg.geomap_region == "face" and model.name == "ict") else ("skin",)


def texture_sheet(maps: PBRMaps, size: int = 256) -> np.ndarray:
    """uint8 contact sheet of albedo, specular, roughness and normal (each ``size``^2)."""
    import cv2

    def rs(img):
        return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)

    return preview.titled_grid([rs(preview.linear_to_srgb8(maps.albedo)),
                                rs(preview.colormap8(maps.specular, 0.2, 1.6)),
                                rs(preview.colormap8(maps.roughness, 0.1, 0.6)),
                                rs(preview.normals_to_rgb8(maps.normal))], 4,
                               ["albedo (sRGB)", "specular rho_s, viridis 0.2-1.6", "roughness, viridis 0.1-0.6",
                                "tangent normal (xyz->rgb)"], [""], "ground-truth PBR maps, neutral (UV)")


def synth_performer(cfg: PerformerConfig, out: str | os.PathLike, seed: int, *, n_frames: int | None = None,
                    csv: str | None = None, model_path: str | None = None, preset_name: str = "") -> Path:
    """Generate a performer run: model, identity, performance, neutral + per-frame assets, previews.

    Returns the run folder path. Same seed and inputs give the same bytes in every data file.
    """
    mpath = resolve_model_path(model_path if model_path is not None else cfg.model)
    model = load_face_model(mpath)
    if cfg.identity is not None:
        if len(cfg.identity) != model.n_identity:
            from ..core.errors import ConfigError
            raise ConfigError(f"identity has {len(cfg.identity)} values, the model has {model.n_identity} modes")
        identity = np.asarray(cfg.identity, np.float32)
    else:
        identity = model.sample_identity(seed, cfg.identity_scale)
    frames = n_frames if n_frames is not None else cfg.frames
    inputs = {}
    if csv:
        left, swap = model_sides(model)
        perf = read_csv(csv, model.expression_names, left, swap, fps=cfg.csv_fps, out_fps=cfg.script.fps)
        if frames is not None:
            perf = perf.with_frames(frames)
        inputs["csv"] = csv
    else:
        if frames is not None and cfg.fit == "truncate":
            perf = generate_script(cfg.script, seed, model.expression_names, None).with_frames(frames)
        else:
            perf = generate_script(cfg.script, seed, model.expression_names, frames)
    N = perf.n_frames
    box, gparts = _geomap_box(model, cfg), _geomap_parts(model, cfg)
    from ..core.config import to_dict
    resolved = to_dict(cfg)
    resolved["model"] = mpath
    resolved["frames"] = N  # what was done (the script's length, the CSV's or --frames)
    run = RunFolder(out, "synth.performer", resolved, seed=seed, inputs=inputs,
                    extra={"preset": preset_name, "model_key": model_key(mpath)})
    root = run.path
    info = {
        "format": FORMAT, "model": {"path": mpath, "key": model_key(mpath), "kind": model.name, "notes": list(model.notes)},
        "identity": [float(x) for x in identity], "seed": int(seed), "fps": perf.fps, "n_frames": N,
        "neutral_frame": perf.neutral_frame, "texture_size": cfg.textures.size, "geomap_size": cfg.geomap_size,
        "geomap_uv_box": list(box), "geomap_parts": list(gparts), "expression_names": list(model.expression_names),
        "source": "csv" if csv else "script",
    }
    write_json(root / "performer.json", info)
    perf.save(root / "performance.json")

    neutral = model.neutral_mesh(identity)
    maps0, layers = neutral_textures(neutral, neutral.positions[model.landmarks], cfg.textures, seed)
    write_mesh_ply(root / "neutral" / "mesh.ply", neutral)
    write_maps(root / "neutral" / "maps.exr", maps0)
    g0, m0 = geometry_map(neutral, cfg.geomap_size, gparts, box, return_mask=True)
    write_geometry(root / "neutral" / "geometry.exr", g0, m0)

    show = set(np.unique(np.linspace(0, N - 1, min(cfg.preview_frames, N)).round().astype(int)).tolist())
    thumbs, wthumbs = [], []
    for f in progress(range(N), desc="performer frames"):
        t = perf.frame_time(f)
        w = perf.weights_at(t)
        R, tr = perf.pose_at(t)
        local = model.mesh(identity, w, None)
        posed = local.with_positions((local.positions.astype(np.float64) @ R.T + tr).astype(np.float32))
        fields = wrinkle_fields(neutral, local, layers, cfg.wrinkles)
        maps = dynamic_maps(maps0, layers, fields, cfg.textures.oxygenation)
        d = frame_dir(root, f)
        write_mesh_ply(d / "mesh.ply", posed)
        g, m = geometry_map(local, cfg.geomap_size, gparts, box, return_mask=True)
        write_geometry(d / "geometry.exr", g, m)
        write_maps(d / "maps.exr", maps)
        from ..core import exr
        exr.write_exr(d / "wrinkles.exr", {"height": fields.height, "compression": fields.compression,
                                           "blood_delta": fields.blood_delta}, half=True)
        write_json(d / "frame.json", {
            "frame": f, "time": t, "weights": {n: float(x) for n, x in zip(model.expression_names, w)},
            "pose": {"R": R.tolist(), "t": [float(x) for x in tr], "angles": [float(x) for x in perf.angles_at(t)]},
            "segment": next((s[0] for s in perf.segments if s[1] <= t < s[2]), ""),
        })
        if f in show:
            thumbs.append(shaded(posed, maps.albedo, cfg.preview_size))
            wthumbs.append(preview.colormap8(-fields.height, 0.0, cfg.wrinkles.depth_mm))
    prev = root / "previews"
    c = min(6, len(thumbs))
    rows = [f"frames {', '.join(str(f) for f in sorted(show)[i:i + c])}" for i in range(0, len(thumbs), c)]
    preview.write_png(prev / "frames.png", preview.titled_grid(thumbs, c, [""] * c, rows,
                                                               "the performance: posed head, shaded albedo"))
    preview.write_png(prev / "textures.png", texture_sheet(maps0))
    import cv2
    ws = [cv2.resize(x, (cfg.preview_size, cfg.preview_size), interpolation=cv2.INTER_AREA) for x in wthumbs]
    preview.write_png(prev / "wrinkles.png", preview.titled_grid(
        ws, c, [""] * c, rows, f"wrinkle depth (UV), viridis 0-{cfg.wrinkles.depth_mm:g} mm"))
    run.finish()
    return root
