"""Editing and wrinkle transfer (Sec. 6.3): the asset's motion drives a stylized character.

The character is given only by its neutral mesh (OBJ with UVs) and neutral textures (an EXR with
``albedo``, ``normal``, ``specular`` and optionally ``roughness`` layers, the training set's
``neutral/textures.exr`` layout), or by another trained asset (its template and neutral
textures: wrinkle transfer between two assets). Per frame of the driving footage:

- **Geometry**: the predicted offsets, predicted vertices minus the asset's neutral (the template
  mesh of the checkpoint, where every geometry map sample is taken), are added to the character's
  neutral. A mesh in the asset's topology (same vertex count and faces) takes them vertex by vertex;
  any other mesh with UVs through UV space: the offsets are rasterized over the template's UV
  layout (:func:`offset_map`, bilinear inside each triangle, dilated at the borders) and sampled
  at the character's vertex UVs.
- **Textures**: the predicted wrinkle maps W, upsampled to the character's texture size, are added
  to its (edited) neutral albedo, normal and specular (normals renormalised), as Eq. 14 adds them
  to the asset's own neutral. Both transfers look the asset's maps up at the character's UVs, so
  a character in another topology must keep the asset's UV layout (e.g. a remeshed or sculpted
  copy of the template that kept its UVs).
- **Material edits** (:class:`MaterialEdit`: specular and roughness scales, albedo tint) are applied
  to the maps the renderer receives.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..core import exr, preview
from ..core.errors import InputError
from ..core.frames import frame_dir
from ..core.runfolder import RunFolder, progress
from ..core.structures import Mesh, PBRMaps
from ..dataset.layout import texture_stack
from ..performer.raster import dilate, rasterize_uv
from . import export
from .footage import face_crops, read_footage
from .predict import Asset
from .render import ViewConfig, pbr_maps, render_mesh


@dataclass(frozen=True)
class MaterialEdit:
    """Edits applied to the character's maps before rendering."""

    specular_scale: float = 1.0
    """Factor on the specular intensity rho_s."""
    roughness_scale: float = 1.0
    """Factor on the GGX roughness alpha."""
    albedo_tint: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    """Per-channel factor on the albedo (linear RGB)."""


@dataclass(frozen=True)
class EditConfig:
    """``diffcap apply edit`` settings."""

    material: MaterialEdit = field(default_factory=MaterialEdit)
    """Material edits of the render."""
    transfer_size: int = 256
    """Side of the UV offset map of the UV-space transfer (meshes in another topology)."""
    roughness: float = 0.35
    """GGX alpha where the character's textures have no roughness layer (or, for
    ``--character-asset``, where that asset carries no neutral roughness map)."""
    max_frames: int = 0
    """Use at most this many footage frames (0 = all)."""
    smooth_window: int = 5
    """Haar crop-box smoothing window (footage without calibration)."""
    renders: int = 3
    """Frames rendered (evenly spaced, first and last included)."""
    view: ViewConfig = field(default_factory=ViewConfig)
    """Camera and lighting of the renders."""


@dataclass(frozen=True)
class Character:
    """A character's neutral: mesh (metres, head frame) and PBR textures."""

    mesh: Mesh
    maps: PBRMaps


def load_character_mesh(path: str | Path) -> Mesh:
    """OBJ with ``vt`` UVs -> Mesh. Raises InputError for other formats or a mesh without UVs."""
    from ..performer.objio import read_obj

    p = Path(path)
    if p.suffix.lower() != ".obj":
        raise InputError(f"{p}: the character mesh must be an OBJ with UVs")
    data = p.read_bytes() if p.is_file() else None
    if data is None:
        raise InputError(f"{p}: character mesh not found")
    if b"\nvt " not in data and not data.startswith(b"vt "):
        raise InputError(f"{p}: the character mesh has no UVs (no 'vt' lines); unwrap it first")
    o = read_obj(p)
    return Mesh(o.positions.astype(np.float32), o.faces, o.uv.astype(np.float32), o.face_uv)


def load_character_maps(path: str | Path, roughness: float) -> PBRMaps:
    """Neutral textures EXR (albedo RGB, normal XYZ, specular, optional roughness) -> PBRMaps."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: character textures not found")
    ch = exr.read_exr(p)
    lay = exr.read_layers(p, {"albedo": "RGB", "normal": "XYZ", "specular": None})
    spec = lay["specular"].reshape(lay["albedo"].shape[:2])
    rough = ch["roughness"] if "roughness" in ch else np.full(spec.shape, roughness, np.float32)
    f = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return PBRMaps(f(lay["albedo"]), f(spec), f(rough), f(lay["normal"]))


def asset_character(asset: Asset, roughness: float) -> Character:
    """Another asset's neutral as the character (wrinkle transfer between two assets): its
    template, neutral stack and neutral roughness map (``roughness`` where it has none)."""
    n = asset.neutral_full.permute(1, 2, 0).cpu().numpy()
    return Character(asset.template, pbr_maps(n, asset.roughness(roughness)))


def same_topology(a: Mesh, b: Mesh) -> bool:
    return a.n_vertices == b.n_vertices and a.faces.shape == b.faces.shape and bool(np.array_equal(a.faces, b.faces))


def vertex_uv(mesh: Mesh) -> np.ndarray:
    """One UV per vertex (the first face corner that uses it), float32 (N, 2)."""
    uv = np.zeros((mesh.n_vertices, 2), np.float32)
    uv[mesh.faces[:, ::-1].ravel()[::-1]] = mesh.uv[mesh.face_uv[:, ::-1].ravel()[::-1]]
    return uv


def offset_map(template: Mesh, offsets: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex offsets (N, 3) of the template -> UV map (size, size, 3) over the whole [0, 1]^2
    UV square (bilinear inside each template triangle, dilated 2 texels) and its mask."""
    r = rasterize_uv(template.uv, template.face_uv, size, size)
    m = r.interpolate(np.asarray(offsets, np.float32)[template.faces])
    return dilate(m, r.mask, iterations=2)


def transfer_offsets(template: Mesh, offsets: np.ndarray, character: Mesh, size: int) -> np.ndarray:
    """Template offsets (N, 3) -> character offsets (M, 3): vertex by vertex in the same topology,
    else through UV space (:func:`offset_map`, sampled at the character's vertex UVs; texels
    outside every template triangle give 0)."""
    if same_topology(template, character):
        return np.asarray(offsets, np.float64)
    from ..performer.geomap import sample_map_masked

    m, mask = offset_map(template, offsets, size)
    return sample_map_masked(m, mask, vertex_uv(character), (0.0, 0.0, 1.0, 1.0)).astype(np.float64)


def edited_textures(char_maps: PBRMaps, W: torch.Tensor, asset: Asset) -> tuple[np.ndarray, np.ndarray]:
    """Character neutral stack + upsampled wrinkle maps W (7, T, T) -> (stack (H, W, 7) with
    unit normals, upsampled W (H, W, 7)) at the character's texture size."""
    n = torch.from_numpy(texture_stack(char_maps.albedo, char_maps.normal, char_maps.specular)).permute(2, 0, 1)
    return asset.full_textures(W, n.to(asset.device))


def apply_material(stack: np.ndarray, rough: np.ndarray, mat: MaterialEdit) -> PBRMaps:
    s = stack.copy()
    s[..., :3] *= np.asarray(mat.albedo_tint, np.float32)
    s[..., 6] *= mat.specular_scale
    return pbr_maps(s, np.clip(rough * mat.roughness_scale, 1e-3, 1.0))


@dataclass(frozen=True)
class EditResult:
    """Fields: vertices float64 (F, M, 3) of the driven character, offsets float64 (F, M, 3)
    added to its neutral, the asset's predicted offsets float64 (F, N, 3), topology path name."""

    vertices: np.ndarray
    offsets: np.ndarray
    predicted_offsets: np.ndarray
    path: str


def apply_edit(checkpoint, footage, out, character: Character, cfg: EditConfig = EditConfig(),
               device: str = "cpu", source: dict | None = None) -> EditResult:
    """Drive ``character`` with the asset and the footage; write meshes, textures, renders."""
    out = Path(out)
    asset = Asset.load(checkpoint, device)
    fo = read_footage(footage, cfg.max_frames)
    crops, _, method = face_crops(fo, asset.model.cfg.image_size, cfg.smooth_window)
    rf = RunFolder(out, "apps.edit", {"checkpoint": str(checkpoint), "footage": str(footage), **(source or {}),
                                      **asdict(cfg)}, inputs={"checkpoint": checkpoint}, extra={"crop_method": method})
    gm, W = asset.decode(asset.encode(asset.images(crops)))
    V = asset.vertices(gm).astype(np.float64)
    pred_off = V - asset.template.positions.astype(np.float64)[None]
    direct = same_topology(asset.template, character.mesh)
    base = character.mesh.positions.astype(np.float64)
    offs = np.stack([transfer_offsets(asset.template, o, character.mesh, cfg.transfer_size) for o in pred_off])
    Vc = base[None] + offs
    export.write_obj(out / "neutral.obj", character.mesh)
    pick = sorted(set(np.linspace(0, len(Vc) - 1, max(1, cfg.renders)).round().astype(int).tolist()))
    sheet = []
    for k in progress(range(len(Vc)), desc="apply edit"):
        d = frame_dir(out, k)
        mesh = character.mesh.with_positions(Vc[k].astype(np.float32))
        export.write_obj(d / "mesh.obj", mesh)
        export.write_ply(d / "mesh.ply", mesh)
        stack, wup = edited_textures(character.maps, W[k], asset)
        export.write_texture_set(d, stack, wup, character.maps.roughness)
        if k in pick:
            img = render_mesh(mesh, apply_material(stack, character.maps.roughness, cfg.material), cfg.view)
            exr.write_exr(d / "render.exr", {"rgb": img}, components={"rgb": "RGB"})
            sheet.append(preview.linear_to_srgb8(img, preview.auto_exposure(img)))
            preview.write_png(d / "render.png", sheet[-1])
    neutral_img = render_mesh(character.mesh, apply_material(texture_stack(character.maps.albedo, character.maps.normal,
                                                                           character.maps.specular),
                                                             character.maps.roughness, cfg.material), cfg.view)
    sheet.insert(0, preview.linear_to_srgb8(neutral_img, preview.auto_exposure(neutral_img)))
    cols = ["character, neutral"] + [f"edited, frame {k}" for k in sorted(pick) if k < len(Vc)][:len(sheet) - 1]
    preview.write_png(out / "renders.png", preview.titled_grid(
        sheet, len(sheet), cols, [""], "the edited character rendered (each tile at its own exposure, sRGB)"))
    export.write_glb(out / "sequence.glb", character.mesh, Vc.astype(np.float32), fo.fps)
    rf.finish()
    return EditResult(Vc, offs, pred_off, "topology" if direct else "uv")
