"""The performer preset (``synth/performer_*.toml``) as a typed config."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from .script import ScriptConfig
from .textures import TextureConfig
from .wrinkles import WrinkleConfig


@dataclass(frozen=True)
class PerformerConfig:
    """Everything ``diffcap synth performer`` needs besides the seed."""

    model: str | None = None
    """ICT face model folder, ``"builtin"``, a head mesh file (.obj/.ply/.glb/.gltf, docs/PERFORMER_LAYOUT.md
    "Your own head"), or None for $DIFFCAP_ICT_PATH / ../shared/ict-facekit/FaceXModel."""
    identity: list[float] | None = None
    """Identity coefficients (M values); None samples them from the seed."""
    identity_scale: float = 1.0
    """Standard deviation of seeded identity coefficients (ICT modes are ~N(0, 1))."""
    frames: int | None = None
    """Number of frames; None: the script's own length. --frames overrides it."""
    fit: Literal["compress", "truncate"] = "compress"
    """How a frame count shorter than the script is met: ``"compress"`` scales every segment to
    fit (all segments appear, faster motion) or ``"truncate"`` keeps real-time speed and stops."""
    geomap_size: int = 256
    """Resolution of the per-frame geometry maps (the paper's 256)."""
    geomap_region: Literal["face", "atlas"] = "face"
    """UV region of the geometry maps: ``"face"`` (ICT face tile, the whole atlas for the built-in
    head) or ``"atlas"`` (the whole [0, 1] atlas)."""
    preview_size: int = 192
    """Side of one shaded frame in the contact sheet."""
    preview_frames: int = 12
    """How many frames (evenly spaced) the contact sheet shows."""
    csv_fps: float = 60.0
    """Timecode frame rate of an imported Live Link Face CSV."""
    script: ScriptConfig = field(default_factory=ScriptConfig)
    """The generated capture script."""
    textures: TextureConfig = field(default_factory=TextureConfig)
    """Neutral ground-truth textures."""
    wrinkles: WrinkleConfig = field(default_factory=WrinkleConfig)
    """Dynamic (per-frame) textures."""

    def __post_init__(self):
        if self.geomap_region not in ("face", "atlas"):
            raise ValueError(f"geomap_region must be 'face' or 'atlas', got {self.geomap_region!r}")
        if not 16 <= self.textures.size <= 8192:
            raise ValueError(f"textures.size {self.textures.size} outside 16..8192")
        if self.fit not in ("compress", "truncate"):
            raise ValueError(f"fit must be 'compress' or 'truncate', got {self.fit!r}")
        if self.frames is not None and self.frames < 1:
            raise ValueError("frames must be >= 1")
        if not 16 <= self.geomap_size <= 4096 or self.preview_size < 16 or self.preview_frames < 1:
            raise ValueError("geomap_size must lie in 16..4096, preview_size >= 16, preview_frames >= 1")
        if self.csv_fps <= 0 or self.identity_scale < 0:
            raise ValueError("csv_fps must be > 0 and identity_scale >= 0")


def load_performer_config(preset: str, overrides=(), frames: int | None = None, where: str | None = None) -> PerformerConfig:
    """Resolve a performer preset (``synth/`` name or ``.toml`` path, + ``key=value`` overrides) into a
    :class:`PerformerConfig`; ``frames`` (when given) replaces the preset's frame count, so the config
    records what was done."""
    from ..core.config import from_dict, preset_path, resolve_preset

    data = resolve_preset(preset, "synth", list(overrides or ()))
    data.pop("description", None)
    if frames:
        data["frames"] = frames
    return from_dict(PerformerConfig, data, where=where or str(preset_path(preset, "synth").name))
