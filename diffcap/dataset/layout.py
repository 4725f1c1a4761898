"""The neural asset's training set on disk: a writer and a typed reader (torch-free).

The layout is documented in ``docs/TRAINING_SET.md``; this module is its only implementation.
Every file is written atomically (``diffcap.core.atomic`` / ``exr.write_exr``) and ``index.json``
is written last (by :meth:`TrainingSetWriter.close`), so a killed builder never leaves a set that
:meth:`TrainingSet.open` accepts.

Frames and views are named by ids: a frame id is an int, a view id a short string (``"v00"``).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..core import exr
from ..core.atomic import write_text
from ..core.errors import InputError
from ..core.frames import frame_rel
from ..core.structures import Mesh, PBRMaps
from ..stage.cameras import Camera
from ..stage.lighting import LightSpec

FORMAT = "diffcap.training_set"
VERSION = 1
SOURCES = ("recovered", "ground_truth")
CROP_SIZE = 256
GEOMETRY_SIZE = 256
TEXTURE_SIZE = 512
TEXTURE_CHANNELS = ("albedo.R", "albedo.G", "albedo.B", "normal.X", "normal.Y", "normal.Z", "specular")
LIGHTS_FORMAT = "diffcap.crop_lights"
CROP_LIGHT_KINDS = ("point", "area", "dome", "olat")
"""Kinds of :class:`~diffcap.stage.lighting.LightSpec` a ``lights.json`` may hold (no envmap: no file references)."""


def camera_to_json(cam: Camera) -> dict:
    """A view's camera record of ``cameras.json`` (docs/TRAINING_SET.md): K, R, t, width, height."""
    return {"K": np.asarray(cam.K).tolist(), "R": np.asarray(cam.R).tolist(),
            "t": np.asarray(cam.t).tolist(), "width": int(cam.width), "height": int(cam.height)}


def camera_from_json(d: Mapping, where: str, name: str = "view") -> Camera:
    """The :meth:`Camera.pinhole` of a ``cameras.json`` record; a malformed one raises InputError naming ``where``."""
    try:
        K, R, t = (np.asarray(d[k], np.float64) for k in ("K", "R", "t"))
        w, h = int(d["width"]), int(d["height"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: bad camera record ({exc})") from None
    if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,):
        raise InputError(f"{where}: camera K/R/t must be 3x3/3x3/3, got {K.shape}/{R.shape}/{t.shape}")
    return Camera.pinhole(K, R, t, w, h, name=name)


@dataclass(frozen=True)
class PointLight:
    """A point light: world position (metres) and RGB radiant intensity (W/sr)."""

    position: tuple[float, float, float]
    intensity: tuple[float, float, float]


@dataclass(frozen=True)
class FrameRecord:
    """One frame of the index.

    Fields:
        id: frame id (int, the performance frame number).
        time: seconds from the start of the performance.
        segment: name of the performance segment the frame belongs to.
        split: ``"train"``, ``"val"`` or ``"test"`` (decided per segment, :func:`segment_splits`).
    """

    id: int
    time: float
    segment: str
    split: str


def texture_stack(albedo: np.ndarray, normal: np.ndarray, specular: np.ndarray) -> np.ndarray:
    """(H, W, 3), (H, W, 3), (H, W) -> float32 (H, W, 7) stack: albedo 3, normal 3, specular 1."""
    return np.concatenate([albedo, normal, specular[..., None]], axis=-1).astype(np.float32)


def segment_splits(names: Sequence[str], val_fraction: float, test_fraction: float) -> tuple[list[str], list[str]]:
    """(val, test) segment names of a performance whose segments are ``names`` in time order.

    The first segment (the neutral) always trains. Of the others, ``max(1, round(f * len(names)))``
    go to test and to val (``val_fraction`` 0 = no val; fewer val when the segments run out),
    spread evenly over the performance (test at the centres of equal parts, val between test
    segments), so each split holds kinds of segments from the whole script (speech, emotions,
    extremes) rather than its tail. Raises InputError for fewer than 2 segments.
    """
    rest = list(names)[1:]
    if not rest:
        raise InputError(f"{len(names)} segment(s): need >= 2 for a train/test split")
    n_test = min(len(rest), max(1, int(round(test_fraction * len(names)))))
    n_val = max(1, int(round(val_fraction * len(names)))) if val_fraction > 0 else 0
    n_val = min(n_val, len(rest) - n_test)
    test_pos = [int((k + 0.5) * len(rest) / n_test) for k in range(n_test)]
    test = [rest[p] for p in test_pos]
    left = [s for s in rest if s not in test]
    val_pos = [int((k + 0.75) * len(left) / n_val) % len(left) for k in range(n_val)]
    val = []
    for p in val_pos:  # distinct even with rounding collisions
        while left[p] in val:
            p = (p + 1) % len(left)
        val.append(left[p])
    return val, test


def _json_dump(path: Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=1, sort_keys=True))


def _check_image(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(arr, np.float32)
    if arr.shape != shape:
        raise InputError(f"{name}: shape {arr.shape}, expected {shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: holds NaN/Inf")
    return arr


class TrainingSetWriter:
    """Writes a training set folder (see docs/TRAINING_SET.md).

    Args:
        out: the folder (created).
        source: ``"recovered"`` or ``"ground_truth"``.
        views: the view ids every frame carries.
        crop_size, geometry_size, texture_size: fixed sizes (defaults 256, 256, 512).
        geometry_uv_box: (u0, v0, u1, v1) region of UV space the geometry maps cover.

    Usage::

        w = TrainingSetWriter(out, "ground_truth", ["v00", "v01"])
        w.set_neutral(neutral_maps, template_mesh, neutral_geometry, neutral_mask)
        w.set_lights([LightSpec("dome", pattern="full")], dome)  # optional: what lit the crops
        w.add_frame(fid, time, segment, crops={...}, masks={...}, geometry=..., geometry_mask=...,
                    R=..., t=..., textures=(albedo, normal, specular), cameras={...})
        w.close(test_segments=["s03"])                  # writes index.json last
    """

    def __init__(self, out: str | os.PathLike, source: str, views: Sequence[str], *, crop_size: int = CROP_SIZE,
                 geometry_size: int = GEOMETRY_SIZE, texture_size: int = TEXTURE_SIZE,
                 geometry_uv_box: Sequence[float] = (0.0, 0.0, 1.0, 1.0)):
        if source not in SOURCES:
            raise InputError(f"training set source must be one of {SOURCES}, got {source!r}")
        if not views:
            raise InputError("training set needs at least one view")
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.source = source
        self.views = [str(v) for v in views]
        self.crop_size, self.geometry_size, self.texture_size = crop_size, geometry_size, texture_size
        self.frames: list[dict] = []
        self.has_neutral = False
        self.has_lights = False
        self.meta: dict = {"geometry_uv_box": [float(x) for x in geometry_uv_box]}
        if len(self.meta["geometry_uv_box"]) != 4:
            raise InputError(f"geometry_uv_box must be (u0, v0, u1, v1), got {geometry_uv_box}")

    def set_neutral(self, maps: PBRMaps, mesh: Mesh, geometry: np.ndarray | None = None,
                    geometry_mask: np.ndarray | None = None) -> None:
        """Store the full-resolution neutral textures, the template mesh (un-posed) and (optionally)
        the neutral geometry map float32 (G, G, 3) head-frame metres with its mask (G, G) in {0, 1}."""
        h, w = maps.resolution
        exr.write_exr(self.out / "neutral" / "textures.exr",
                      {"albedo": maps.albedo, "normal": maps.normal, "specular": maps.specular,
                       "roughness": maps.roughness}, half=True, components={"normal": "XYZ"})
        np.savez(self.out / "neutral" / "mesh.tmp.npz", positions=mesh.positions.astype(np.float32),
                 faces=mesh.faces.astype(np.int32), uv=mesh.uv.astype(np.float32),
                 face_uv=mesh.face_uv.astype(np.int32))
        os.replace(self.out / "neutral" / "mesh.tmp.npz", self.out / "neutral" / "mesh.npz")
        if geometry is not None:
            g = self.geometry_size
            geometry = _check_image("neutral geometry", geometry, (g, g, 3))
            mask = _check_image("neutral geometry mask", geometry_mask, (g, g))
            exr.write_exr(self.out / "neutral" / "geometry.exr", {"P": geometry, "mask": mask},
                          components={"P": "XYZ"})
        self.meta["neutral_texture_size"] = [int(h), int(w)]
        self.meta["neutral_geometry"] = geometry is not None
        self.has_neutral = True

    def set_lights(self, lights: Iterable[LightSpec | PointLight], dome=None) -> None:
        """Store the lights that lit the crops, all lit together (``lights.json``), as
        :class:`~diffcap.stage.lighting.LightSpec` records (a :class:`PointLight` becomes a ``point``
        one); ``dome`` (a :class:`~diffcap.stage.dome.Dome`, needed by dome/olat lights) is stored
        as ``dome.toml``. Used by the stage-3 render loss."""
        from ..core.config import dump_toml, to_dict

        specs = [LightSpec("point", position=tuple(map(float, L.position)), intensity=tuple(map(float, L.intensity)))
                 if isinstance(L, PointLight) else L for L in lights]
        if not specs:
            raise InputError("set_lights: no light given")
        bad = [L.kind for L in specs if L.kind not in CROP_LIGHT_KINDS]
        if bad:
            raise InputError(f"set_lights: light kind(s) {bad} cannot be stored (one of {', '.join(CROP_LIGHT_KINDS)})")
        if any(L.needs_dome for L in specs) and dome is None:
            raise InputError("set_lights: dome/olat lights need the dome (pass dome=)")
        if dome is not None:
            dump_toml(self.out / "dome.toml", dome.config)
        recs = [{k: v for k, v in to_dict(L).items() if k != "path"} for L in specs]
        _json_dump(self.out / "lights.json", {"format": LIGHTS_FORMAT, "lights": recs,
                                              "dome": "dome.toml" if dome is not None else None})
        self.has_lights = True

    def add_frame(self, fid: int, time: float, segment: str, *, crops: Mapping[str, np.ndarray],
                  masks: Mapping[str, np.ndarray], geometry: np.ndarray, geometry_mask: np.ndarray,
                  R: np.ndarray, t: np.ndarray, textures: tuple[np.ndarray, np.ndarray, np.ndarray],
                  cameras: Mapping[str, Camera] | None = None) -> None:
        """Write one frame.

        Args:
            crops: view id -> float32 (S, S, 3) linear RGB aligned face crop (S = crop_size), background 0.
            masks: view id -> float32 (S, S) face mask in [0, 1].
            geometry: float32 (G, G, 3) geometry map, head frame (un-posed), metres.
            geometry_mask: float32 (G, G), 1 where a texel lies on the mesh.
            R, t: head pose, ``X_world = R @ X_head + t`` (float (3, 3), (3,)).
            textures: (albedo (T, T, 3), normal (T, T, 3) tangent space, specular (T, T)), stabilized.
            cameras: view id -> :class:`Camera` of the crop (optional).
        """
        fid = int(fid)
        if any(f["id"] == fid for f in self.frames):
            raise InputError(f"frame {fid} added twice")
        missing = [v for v in self.views if v not in crops or v not in masks]
        if missing:
            raise InputError(f"frame {fid}: no crop/mask for view(s) {', '.join(missing)}")
        d = self.out / frame_rel(fid)
        s, g, tx = self.crop_size, self.geometry_size, self.texture_size
        for v in self.views:
            rgb = _check_image(f"frame {fid} view {v} crop", crops[v], (s, s, 3))
            m = _check_image(f"frame {fid} view {v} mask", masks[v], (s, s))
            exr.write_exr(d / f"view_{v}.exr", {"rgb": rgb, "mask": m}, half=["mask"])
        geometry = _check_image(f"frame {fid} geometry", geometry, (g, g, 3))
        gm = _check_image(f"frame {fid} geometry mask", geometry_mask, (g, g))
        exr.write_exr(d / "geometry.exr", {"P": geometry, "mask": gm}, components={"P": "XYZ"}, half=["mask"])
        alb, nrm, spec = textures
        stack = texture_stack(_check_image(f"frame {fid} albedo", alb, (tx, tx, 3)),
                              _check_image(f"frame {fid} normal", nrm, (tx, tx, 3)),
                              _check_image(f"frame {fid} specular", spec, (tx, tx)))
        exr.write_exr(d / "textures.exr", {"albedo": stack[..., :3], "normal": stack[..., 3:6],
                                           "specular": stack[..., 6]}, half=True, components={"normal": "XYZ"})
        R = np.asarray(R, np.float64)
        t = np.asarray(t, np.float64)
        if R.shape != (3, 3) or t.shape != (3,):
            raise InputError(f"frame {fid}: pose R/t must be (3, 3)/(3,), got {R.shape}/{t.shape}")
        _json_dump(d / "pose.json", {"R": R.tolist(), "t": t.tolist()})
        if cameras is not None:
            _json_dump(d / "cameras.json", {v: camera_to_json(cameras[v]) for v in self.views})
        self.frames.append({"id": fid, "time": float(time), "segment": str(segment),
                            "cameras": cameras is not None})

    def close(self, test_segments: Iterable[str], extra: Mapping | None = None,
              val_segments: Iterable[str] = ()) -> Path:
        """Write ``index.json`` (last). ``test_segments`` go to the test split, ``val_segments`` to
        the validation split (model selection), the rest to train."""
        if not self.has_neutral:
            raise InputError("training set: set_neutral() was never called")
        if not self.frames:
            raise InputError("training set: no frames added")
        segs = sorted({f["segment"] for f in self.frames})
        test = sorted(set(test_segments))
        val = sorted(set(val_segments))
        if set(val) & set(test):
            raise InputError(f"segment(s) {sorted(set(val) & set(test))} in both the val and test splits")
        unknown = [s for s in test + val if s not in segs]
        if unknown:
            raise InputError(f"test segment(s) {unknown} not among the frames' segments {segs}")
        index = {
            "format": FORMAT, "version": VERSION, "source": self.source, "views": self.views,
            "crop_size": self.crop_size, "geometry_size": self.geometry_size, "texture_size": self.texture_size,
            "lights": self.has_lights, **self.meta,
            "frames": sorted(({k: f[k] for k in ("id", "time", "segment")} | {"cameras": f["cameras"]}
                              for f in self.frames), key=lambda f: f["id"]),
            "split": {"train": [s for s in segs if s not in test and s not in val], "val": val, "test": test},
            **dict(extra or {}),
        }
        path = self.out / "index.json"
        _json_dump(path, index)
        return path


class TrainingSet:
    """Read-only view of a training set folder. Open with :meth:`open`.

    Attributes:
        root: the folder; index: the parsed ``index.json``; source: ``"recovered"``/``"ground_truth"``;
        views: view ids; frames: list of :class:`FrameRecord` (sorted by id);
        crop_size, geometry_size, texture_size: ints; geometry_uv_box: (u0, v0, u1, v1).
    """

    def __init__(self, root: Path, index: dict):
        self.root = root
        self.index = index
        self.source = index["source"]
        self.views = list(index["views"])
        self.crop_size = int(index["crop_size"])
        self.geometry_size = int(index["geometry_size"])
        self.texture_size = int(index["texture_size"])
        seg_split = {s: k for k in ("train", "val", "test") for s in index["split"].get(k, [])}
        self.frames = [FrameRecord(int(f["id"]), float(f["time"]), str(f["segment"]), seg_split[f["segment"]])
                       for f in index["frames"]]
        self._by_id = {f.id: f for f in self.frames}
        self._cams = {int(f["id"]): bool(f.get("cameras")) for f in index["frames"]}
        self.geometry_uv_box = tuple(float(x) for x in index.get("geometry_uv_box", (0.0, 0.0, 1.0, 1.0)))

    @classmethod
    def open(cls, root: str | os.PathLike, check_files: bool = True) -> "TrainingSet":
        """Parse and check ``index.json``; with ``check_files`` every listed file must exist.

        Raises:
            InputError: missing folder/index, wrong format, a frame in both splits, a segment in
                no split, or a missing file (named).
        """
        root = Path(root)
        ip = root / "index.json"
        if not ip.is_file():
            raise InputError(f"{root}: not a training set (no index.json)")
        try:
            index = json.loads(ip.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{ip}: invalid JSON ({exc})") from None
        if index.get("format") != FORMAT:
            raise InputError(f"{ip}: format is {index.get('format')!r}, expected {FORMAT!r}")
        for key in ("source", "views", "frames", "split", "crop_size", "geometry_size", "texture_size"):
            if key not in index:
                raise InputError(f"{ip}: missing key {key!r}")
        if index["source"] not in SOURCES:
            raise InputError(f"{ip}: source {index['source']!r} not one of {SOURCES}")
        train, val, test = (set(index["split"].get(k, [])) for k in ("train", "val", "test"))
        for a, b, na, nb in ((train, test, "train", "test"), (train, val, "train", "val"), (val, test, "val", "test")):
            if a & b:
                raise InputError(f"{ip}: segment(s) {sorted(a & b)} in both {na} and {nb} splits")
        segs = {f["segment"] for f in index["frames"]}
        if segs - train - val - test:
            raise InputError(f"{ip}: segment(s) {sorted(segs - train - val - test)} in no split")
        ids = [f["id"] for f in index["frames"]]
        if len(ids) != len(set(ids)):
            raise InputError(f"{ip}: duplicate frame ids")
        ts = cls(root, index)
        if check_files:
            ts.check_files()
        return ts

    def check_files(self) -> None:
        """Raise InputError naming the first missing file."""
        need = [self.root / "neutral" / "textures.exr", self.root / "neutral" / "mesh.npz"]
        if self.index.get("lights"):
            need.append(self.root / "lights.json")
        for f in self.frames:
            d = self.root / frame_rel(f.id)
            need += [d / f"view_{v}.exr" for v in self.views]
            need += [d / "geometry.exr", d / "textures.exr", d / "pose.json"]
            if self._cams[f.id]:
                need.append(d / "cameras.json")
        for p in need:
            if not p.is_file():
                raise InputError(f"training set {self.root}: missing file {p.relative_to(self.root)}")

    # -- per-frame records ---------------------------------------------------------------------
    def frame(self, fid: int) -> FrameRecord:
        if fid not in self._by_id:
            raise InputError(f"training set {self.root}: no frame {fid}")
        return self._by_id[fid]

    def split_ids(self, split: str) -> list[int]:
        """Frame ids of ``"train"``, ``"val"`` or ``"test"``, sorted (as stored in index.json; the
        asset uses :func:`diffcap.asset.splits.split_frames`, which also covers sets without val)."""
        return [f.id for f in self.frames if f.split == split]

    def crop(self, fid: int, view: str) -> tuple[np.ndarray, np.ndarray]:
        """(rgb float32 (S, S, 3) linear, mask float32 (S, S)) of one frame and view."""
        self.frame(fid)
        if view not in self.views:
            raise InputError(f"training set {self.root}: no view {view!r} (views: {self.views})")
        s = self.crop_size
        p = self.root / frame_rel(fid) / f"view_{view}.exr"
        L = exr.read_layers(p, {"rgb": "RGB", "mask": None}, shape=(s, s))
        return L["rgb"], L["mask"][..., 0]

    def geometry(self, fid: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions float32 (G, G, 3) head-frame metres, mask float32 (G, G)) of one frame."""
        self.frame(fid)
        g = self.geometry_size
        L = exr.read_layers(self.root / frame_rel(fid) / "geometry.exr", {"P": "XYZ", "mask": None}, shape=(g, g))
        return L["P"], L["mask"][..., 0]

    def pose(self, fid: int) -> tuple[np.ndarray, np.ndarray]:
        """Head pose (R float64 (3, 3), t float64 (3,)): ``X_world = R @ X_head + t``."""
        self.frame(fid)
        p = self.root / frame_rel(fid) / "pose.json"
        d = _read_json(p)
        R, t = np.asarray(d.get("R"), np.float64), np.asarray(d.get("t"), np.float64)
        if R.shape != (3, 3) or t.shape != (3,):
            raise InputError(f"{p}: pose R/t must be 3x3 / 3, got {R.shape} / {t.shape}")
        return R, t

    def textures(self, fid: int) -> np.ndarray:
        """Stabilized texture stack float32 (T, T, 7): albedo 3, normal 3, specular 1."""
        self.frame(fid)
        tx = self.texture_size
        L = exr.read_layers(self.root / frame_rel(fid) / "textures.exr",
                            {"albedo": "RGB", "normal": "XYZ", "specular": None}, shape=(tx, tx))
        return np.concatenate([L["albedo"], L["normal"], L["specular"]], axis=-1)

    def cameras(self, fid: int) -> dict[str, Camera] | None:
        """view id -> :class:`Camera` of the frame's crops, or None when the set has none."""
        self.frame(fid)
        if not self._cams[fid]:
            return None
        p = self.root / frame_rel(fid) / "cameras.json"
        d = _read_json(p)
        missing = [v for v in self.views if v not in d]
        if missing:
            raise InputError(f"{p}: no camera for view(s) {missing}")
        return {v: camera_from_json(d[v], f"{p} view {v}", name=v) for v in self.views}

    # -- per-set records -----------------------------------------------------------------------
    def neutral_maps(self) -> PBRMaps:
        """Full-resolution neutral textures."""
        L = exr.read_layers(self.root / "neutral" / "textures.exr",
                            {"albedo": "RGB", "normal": "XYZ", "specular": None, "roughness": None})
        return PBRMaps(L["albedo"], L["specular"][..., 0], L["roughness"][..., 0], L["normal"])

    def neutral_geometry(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(positions (G, G, 3), mask (G, G)) of the neutral frame, or None if not stored."""
        p = self.root / "neutral" / "geometry.exr"
        if not p.is_file():
            return None
        g = self.geometry_size
        L = exr.read_layers(p, {"P": "XYZ", "mask": None}, shape=(g, g))
        return L["P"], L["mask"][..., 0]

    def template_mesh(self) -> Mesh:
        """The mesh topology (neutral positions, faces, UVs) used to sample geometry maps back to vertices."""
        p = self.root / "neutral" / "mesh.npz"
        try:
            with np.load(p) as z:
                return Mesh(z["positions"], z["faces"], z["uv"], z["face_uv"])
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{p}: bad template mesh ({exc})") from None

    def lights(self) -> list[LightSpec] | None:
        """The lights that lit the crops (lit together), or None for a set without ``lights.json``.
        Sets written before the format had a name hold ``point_lights`` only: read as ``point`` lights."""
        if not self.index.get("lights"):
            return None
        p = self.root / "lights.json"
        d = _read_json(p)
        if "point_lights" in d and "format" not in d:
            try:
                return [LightSpec("point", position=tuple(map(float, L["position"])),
                                  intensity=tuple(map(float, L["intensity"]))) for L in d["point_lights"]]
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"{p}: bad light record ({exc})") from None
        if d.get("format") != LIGHTS_FORMAT or not isinstance(d.get("lights"), list) or not d["lights"]:
            raise InputError(f"{p}: not a {LIGHTS_FORMAT!r} file with a non-empty 'lights' list")
        from ..core.config import from_dict
        from ..core.errors import ConfigError

        out = []
        for k, rec in enumerate(d["lights"]):
            try:
                L = from_dict(LightSpec, rec, f"{p} light {k}")
            except ConfigError as exc:
                raise InputError(str(exc)) from None
            if L.kind not in CROP_LIGHT_KINDS:
                raise InputError(f"{p} light {k}: kind {L.kind!r} is not one of {', '.join(CROP_LIGHT_KINDS)}")
            out.append(L)
        if any(L.needs_dome for L in out) and self.dome() is None:
            raise InputError(f"{p}: dome/olat lights but no dome.toml in the training set")
        return out

    def dome(self):
        """The :class:`~diffcap.stage.dome.Dome` of ``dome.toml`` (the dome that lit the crops), or None."""
        p = self.root / "dome.toml"
        if not p.is_file():
            return None
        from ..core.config import from_dict, load_toml
        from ..core.errors import ConfigError
        from ..stage.config import DomeConfig
        from ..stage.dome import Dome

        try:
            return Dome(from_dict(DomeConfig, load_toml(p), str(p)))
        except ConfigError as exc:
            raise InputError(str(exc)) from None


def _read_json(p: Path) -> dict:
    if not p.is_file():
        raise InputError(f"{p}: file not found")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: invalid JSON ({exc})") from None
