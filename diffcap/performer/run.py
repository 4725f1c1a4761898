"""The performer run folder: what ``diffcap synth performer`` writes and :class:`PerformerRun` reads.

Layout (docs/PERFORMER_LAYOUT.md)::

    config.toml  manifest.json      resolved preset, manifest (diffcap.core.runfolder)
    performer.json                  model path + key, identity, fps, n_frames, neutral frame, sizes
    performance.json                the Performance (curves: evaluable at any time)
    neutral/mesh.ply                neutral mesh of the identity (un-posed; split at UV seams, "vid")
    neutral/maps.exr                neutral PBR maps (half): albedo.RGB, specular, roughness, normal.XYZ
    neutral/geometry.exr            neutral geometry map: P.XYZ (float32, metres), mask
    frames/fNNNN/mesh.ply           posed world mesh at the frame time
    frames/fNNNN/geometry.exr       geometry map of the UN-posed (head-local) surface
    frames/fNNNN/maps.exr           the frame's dynamic PBR maps (half)
    frames/fNNNN/wrinkles.exr       height (mm), compression, blood_delta (half)
    frames/fNNNN/frame.json         time, weights (by name), pose R, t, angles
    previews/frames.png, previews/textures.png, previews/wrinkles.png
"""
from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np

from ..core import exr
from ..core.atomic import atomic_path, write_text
from ..core.errors import InputError
from ..core.frames import frame_dir
from ..core.structures import Mesh, PBRMaps
from .facemodel import FaceModel, load_face_model, model_key
from .performance import Performance

FORMAT = "diffcap.performer/1"
MAP_LAYERS = {"albedo": "RGB", "specular": None, "roughness": None, "normal": "XYZ"}


def write_maps(path: str | os.PathLike, maps: PBRMaps, half: bool = True) -> None:
    """PBR maps -> one EXR (layers albedo.R/G/B, specular, roughness, normal.X/Y/Z)."""
    exr.write_exr(path, {"albedo": maps.albedo, "specular": maps.specular, "roughness": maps.roughness,
                         "normal": maps.normal}, half=half, components={"albedo": "RGB", "normal": "XYZ"})


def read_maps(path: str | os.PathLike) -> PBRMaps:
    """Inverse of :func:`write_maps` (normals renormalized after half storage)."""
    lay = exr.read_layers(path, MAP_LAYERS)
    n = lay["normal"]
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return PBRMaps(lay["albedo"], lay["specular"][..., 0], lay["roughness"][..., 0], n.astype(np.float32))


def write_geometry(path, gmap: np.ndarray, mask: np.ndarray) -> None:
    exr.write_exr(path, {"P": gmap, "mask": mask.astype(np.float32)}, components={"P": "XYZ"})


def read_geometry(path) -> tuple[np.ndarray, np.ndarray]:
    lay = exr.read_layers(path, {"P": "XYZ", "mask": None})
    return lay["P"], lay["mask"][..., 0] > 0.5


def write_mesh_ply(path, mesh: Mesh, parts=("skin", "eyes", "teeth", "gums", "mouth")) -> None:
    """Binary PLY via trimesh: vertices split at UV seams with per-vertex UVs and the model
    vertex id ``vid``; faces of the render parts."""
    import trimesh

    P, F, UV, _, vid = mesh.render_arrays([p for p in parts if p in mesh.parts])
    tm = trimesh.Trimesh(vertices=P, faces=F, process=False)
    tm.visual = trimesh.visual.TextureVisuals(uv=UV)
    tm.vertex_attributes["vid"] = vid.astype(np.int32)
    data = trimesh.exchange.ply.export_ply(tm, encoding="binary", include_attributes=True)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def write_json(path, obj) -> None:
    write_text(path, json.dumps(obj, sort_keys=True, indent=1))


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: missing (not a performer run folder?)") from None
    except ValueError as exc:
        raise InputError(f"{path}: corrupt JSON ({exc})") from None


class PerformerRun:
    """Read access to a performer run folder (see the module docstring for the layout).

    Geometry at any time comes from re-evaluating the face model with the stored identity and
    performance (:meth:`mesh_at`), so subframes between frames move; textures are per frame.
    """

    def __init__(self, root: Path, info: dict, performance: Performance, model_path: str | None = None):
        self.root = Path(root)
        self.info = info
        self.performance = performance
        self._model_path = model_path

    @classmethod
    def open(cls, root: str | os.PathLike, model_path: str | None = None) -> "PerformerRun":
        """Open a run folder. ``model_path`` overrides the model location stored in the run."""
        root = Path(root)
        info = _read_json(root / "performer.json")
        if info.get("format") != FORMAT:
            raise InputError(f"{root / 'performer.json'}: format {info.get('format')!r}, expected {FORMAT!r}")
        perf = Performance.load(root / "performance.json")
        return cls(root, info, perf, model_path)

    # ------------------------------------------------------------ metadata
    @property
    def n_frames(self) -> int:
        return int(self.info["n_frames"])

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def neutral_frame(self) -> int:
        """Index of the neutral reference frame (weights 0, identity pose)."""
        return int(self.info["neutral_frame"])

    @property
    def model_path(self) -> str:
        """Where the face model is read from (``"builtin"`` for the fallback head)."""
        return self._model_path or self.info["model"]["path"]

    @property
    def identity(self) -> np.ndarray:
        """float32 (M,) identity coefficients."""
        return np.asarray(self.info["identity"], np.float32)

    @property
    def texture_size(self) -> int:
        return int(self.info["texture_size"])

    def frame_time(self, f: int) -> float:
        """Seconds at which frame f is sampled (f / fps; frame f covers [f/fps, (f+1)/fps))."""
        self._check_frame(f)
        return float(f) / self.fps

    def _check_frame(self, f: int) -> None:
        if not 0 <= int(f) < self.n_frames:
            raise InputError(f"{self.root}: frame {f} outside 0..{self.n_frames - 1}")

    # ------------------------------------------------------------ geometry
    @functools.cached_property
    def model(self) -> FaceModel:
        """The face model (checked against the key stored at write time)."""
        key = model_key(self.model_path)
        if key != self.info["model"]["key"] and model_key(self.model_path, legacy=True) != self.info["model"]["key"]:
            raise InputError(f"{self.root}: the face model at {self.model_path} changed since the run was written "
                             f"(key {key} != {self.info['model']['key']}); pass model_path= to override")
        return load_face_model(self.model_path)

    def weights(self, f: int) -> np.ndarray:
        """float32 (E,) expression weights at frame f."""
        return self.performance.weights_at(self.frame_time(f))

    def pose(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), t (3,) metres) head pose at frame f."""
        return self.performance.pose_at(self.frame_time(f))

    def mesh_at(self, t: float, posed: bool = True) -> Mesh:
        """World mesh at any time t (seconds), re-evaluated from the model (posed unless posed=False)."""
        w = self.performance.weights_at(float(t))
        pose = self.performance.pose_at(float(t)) if posed else None
        return self.model.mesh(self.identity, w, pose)

    def mesh(self, f: int, posed: bool = True) -> Mesh:
        """Mesh at frame f's time."""
        return self.mesh_at(self.frame_time(f), posed)

    def neutral_mesh(self) -> Mesh:
        """The identity's un-posed neutral mesh."""
        return self.model.neutral_mesh(self.identity)

    # ------------------------------------------------------------ textures
    def neutral_maps(self) -> PBRMaps:
        """The neutral PBR maps (texture_size^2)."""
        return read_maps(self.root / "neutral" / "maps.exr")

    def maps(self, f: int) -> PBRMaps:
        """Frame f's dynamic PBR maps (albedo with blood flow, normal with wrinkles)."""
        self._check_frame(f)
        return read_maps(frame_dir(self.root, f) / "maps.exr")

    def wrinkle_maps(self, f: int) -> dict[str, np.ndarray]:
        """Frame f minus neutral: ``albedo`` (H, W, 3), ``specular`` (H, W), ``roughness`` (H, W),
        ``normal`` (H, W, 3) differences, plus the fields ``height`` (mm), ``compression``,
        ``blood_delta`` (H, W). All zero at the neutral frame."""
        a, n = self.maps(f), self.neutral_maps()
        lay = exr.read_layers(frame_dir(self.root, f) / "wrinkles.exr", ("height", "compression", "blood_delta"))
        return {"albedo": a.albedo - n.albedo, "specular": a.specular - n.specular,
                "roughness": a.roughness - n.roughness, "normal": a.normal - n.normal,
                **{k: v[..., 0] for k, v in lay.items()}}

    def geometry_map(self, f: int, with_mask: bool = False):
        """Frame f's geometry map float32 (S, S, 3): the UN-posed (head-local) surface positions,
        metres, over ``info["geomap_uv_box"]``; ``with_mask`` also returns the bool (S, S) mask."""
        self._check_frame(f)
        g, m = read_geometry(frame_dir(self.root, f) / "geometry.exr")
        return (g, m) if with_mask else g

    def frame_info(self, f: int) -> dict:
        """The frame's ``frame.json`` (time, weights by name, pose)."""
        self._check_frame(f)
        return _read_json(frame_dir(self.root, f) / "frame.json")
