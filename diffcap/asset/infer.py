"""Inference (Eq. 19): face crops -> geometry (mesh + geometry map) and full-resolution textures.

``infer_folder(checkpoint, images, out)`` reads every crop (EXR with an ``rgb`` layer and an
optional ``mask`` layer, e.g. a training set's ``frames/*/view_*.exr``, or a training-set folder)
and writes per input ``<name>/geometry.exr`` (P.XYZ head-frame metres + mask), ``<name>/mesh.ply``
(the template mesh with vertices sampled from the decoded map), ``<name>/textures.exr`` (albedo,
normal, specular at the neutral's full resolution: upsampled wrinkle maps + neutral) and PNG
previews; view and pose latents are ignored.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..core import exr, preview
from ..core.errors import InputError
from ..core.runfolder import RunFolder, progress
from ..core.structures import Mesh
from .data import GeometryNorm
from .model import build_model, evaluated_state


def load_checkpoint(path: str | Path, device: str = "cpu"):
    """-> (model in eval mode, checkpoint dict). Raises InputError on a missing, foreign or unsafe
    file (loaded with ``weights_only=True``: no pickled code runs). The weights are those
    validation evaluated (:func:`~diffcap.asset.model.evaluated_state`: the average when the run
    averaged its weights, ``last.pt`` included)."""
    from ..core.checkpoint import load_checkpoint as load_safe

    p = Path(path)
    ck = load_safe(p, device, "asset checkpoint")
    if not isinstance(ck, dict) or "model_args" not in ck:
        raise InputError(f"{p}: not a diffcap asset checkpoint (no model_args)")
    model = build_model(ck["model_args"])
    model.load_state_dict(evaluated_state(ck, model))
    return model.eval().to(device), ck


def _inputs(images: Path) -> list[tuple[str, Path]]:
    if images.is_file():
        return [(images.stem, images)]
    if (images / "index.json").is_file():
        files = sorted(images.glob("frames/*/view_*.exr"))
        return [(f"{f.parent.name}_{f.stem}", f) for f in files]
    files = sorted(images.glob("*.exr"))
    if not files:
        raise InputError(f"{images}: no .exr crops found")
    return [(f.stem, f) for f in files]


def _load_crop(path: Path, size: int, scale: float) -> torch.Tensor:
    ch = exr.read_exr(path)
    rgb = exr.layer(ch, "rgb", "RGB", source=path) if "rgb.R" in ch else exr.layer(ch, "", "RGB", source=path)
    if "mask" in ch:
        rgb = rgb * ch["mask"][..., None]
    if rgb.shape[0] != rgb.shape[1]:
        raise InputError(f"{path}: crop must be square, got {rgb.shape[1]}x{rgb.shape[0]}")
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None]
    return F.interpolate(x, size=(size, size), mode="area" if rgb.shape[0] > size else "bilinear") * scale


def _sample_vertices_np(gmap: np.ndarray, mesh: Mesh, box) -> np.ndarray:
    from .render_loss import sample_vertices, uv_to_grid

    pos = mesh.positions.copy()
    u0, v0, u1, v1 = box
    # one UV per vertex: the first face corner that uses it
    uv_of = np.zeros((mesh.n_vertices, 2), np.float32)
    uv_of[mesh.faces.ravel()] = mesh.uv[mesh.face_uv.ravel()]
    inside = (uv_of[:, 0] >= u0) & (uv_of[:, 0] <= u1) & (uv_of[:, 1] >= v0) & (uv_of[:, 1] <= v1)
    s = sample_vertices(torch.from_numpy(gmap).permute(2, 0, 1), uv_to_grid(uv_of, box)).numpy()
    pos[inside] = s[inside]
    return pos


def write_ply(path: Path, positions: np.ndarray, faces: np.ndarray) -> None:
    """Binary PLY via trimesh, written atomically."""
    import trimesh

    from ..core.atomic import atomic_path

    with atomic_path(path) as tmp:
        trimesh.Trimesh(positions, faces, process=False).export(tmp, file_type="ply")


@torch.no_grad()
def infer_folder(checkpoint: str | Path, images: str | Path, out: str | Path, device: str = "cpu") -> list[str]:
    """Run Eq. 19 on every crop under ``images``; returns the output names."""
    model, ck = load_checkpoint(checkpoint, device)
    norm = GeometryNorm(tuple(ck["norm"]["centre"]), float(ck["norm"]["scale"]))
    inputs = _inputs(Path(images))
    rf = RunFolder(out, "asset.infer", {"checkpoint": str(checkpoint), "images": str(images)},
                   inputs={"checkpoint": checkpoint})
    tm = ck["template"]
    mesh = Mesh(np.asarray(tm["positions"]), np.asarray(tm["faces"]), np.asarray(tm["uv"]), np.asarray(tm["face_uv"]))
    box = tuple(ck.get("geometry_uv_box", (0.0, 0.0, 1.0, 1.0)))
    neutral_full = ck["neutral_full"].float().to(device)
    sheet = []
    for name, path in progress(inputs, desc="infer"):
        img = _load_crop(path, model.cfg.image_size, float(ck["image_scale"])).to(device)
        G, W, _ = model.infer(img)
        full = model.tex.full(W, neutral_full)[0].permute(1, 2, 0).cpu().numpy()
        Gm = norm.inverse(G[0].permute(1, 2, 0).cpu().numpy()).astype(np.float32)
        d = Path(out) / name
        gsize = model.cfg.geometry_size
        mask = np.ones((gsize, gsize), np.float32) if "geometry_mask" not in ck else np.asarray(ck["geometry_mask"])
        exr.write_exr(d / "geometry.exr", {"P": Gm * mask[..., None], "mask": mask}, components={"P": "XYZ"})
        exr.write_exr(d / "textures.exr", {"albedo": full[..., :3], "normal": full[..., 3:6], "specular": full[..., 6]},
                      half=True, components={"normal": "XYZ"})
        write_ply(d / "mesh.ply", _sample_vertices_np(Gm, mesh, box), mesh.faces)
        alb8 = preview.linear_to_srgb8(np.clip(full[..., :3], 0, 1))
        preview.write_png(d / "albedo.png", alb8)
        preview.write_png(d / "normal.png", preview.normals_to_rgb8(full[..., 3:6]))
        gn = np.clip(G[0].permute(1, 2, 0).cpu().numpy(), -1, 1)
        preview.write_png(d / "geometry.png", preview.normals_to_rgb8(gn))
        if len(sheet) < 24:
            import cv2

            s = 128
            crop8 = preview.linear_to_srgb8(np.clip(img[0].permute(1, 2, 0).cpu().numpy() / 2, 0, 1))
            sheet += [cv2.resize(crop8, (s, s)), cv2.resize(preview.normals_to_rgb8(gn), (s, s), interpolation=cv2.INTER_NEAREST),
                      cv2.resize(alb8, (s, s), interpolation=cv2.INTER_AREA)]
    names = [str(n)[:20] for n, _ in inputs][:len(sheet) // 3]
    rows = [" / ".join(names[i:i + 2]) for i in range(0, len(names), 2)]
    preview.write_png(Path(out) / "previews.png", preview.titled_grid(
        sheet, 6, ["input crop", "geometry map", "albedo"] * 2, rows,
        "inferred assets, two inputs a row (named left); geometry maps xyz in [-1, 1] as rgb"))
    rf.finish()
    return [n for n, _ in inputs]
