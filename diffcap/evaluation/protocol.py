"""Evaluation protocols (``eval/protocol_*.toml``): what ``diffcap eval`` trains, renders and measures."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..core.config import from_dict, preset_path, resolve_preset
from ..core.errors import ConfigError
from .baselines import DAMConfig, LaineConfig


@dataclass(frozen=True)
class DataConfig:
    """Where the frames come from."""

    performer: str = "ict"
    """The truth of the comparisons: ``ict`` (an ICT Face Model performer made by ``diffcap synth performer``
    from ``performer_preset`` into OUT/performer; the face model as that command resolves it), ``toy`` (the
    built-in toy height field) or an existing performer run folder."""
    performer_preset: str = "performer_tiny"
    """synth/ preset of the ``ict`` performer."""
    performer_seed: int = 7
    """Seed of the ``ict`` performer (identity, script, textures) and of the toy performer."""
    performer_overrides: list[str] = field(default_factory=list)
    """``key=value`` overrides of the ``ict`` performer's preset (e.g. ``textures.size=512``)."""
    frames: int = 24
    """Frames of the ``ict``/toy performer (the script is fitted to them), or the first N of a given run (0 = all)."""
    segment_length: int = 4
    """Frames per segment (the train/test split is per segment)."""
    chunk_segments: bool = True
    """Segments are chunks of ``segment_length`` consecutive frames, not the script's labelled parts (a
    short script's parts are a frame or two; the jitter ablation needs consecutive test frames)."""
    spp: int = 4
    """Samples per pixel of the training set's crops."""
    training_set: str = ""
    """An existing training set built from that performer (empty: built into OUT/dataset)."""


@dataclass(frozen=True)
class AssetConfig:
    """The asset under test."""

    preset: str = "tiny"
    """train/ preset of the asset (and of the ablations, with their overrides on top)."""
    overrides: list[str] = field(default_factory=list)
    """``key=value`` overrides of the preset for every asset run."""
    checkpoint: str = ""
    """A trained ``last.pt``/``best.pt`` to evaluate instead of training one (its training set must be the protocol's)."""


@dataclass(frozen=True)
class AblationConfig:
    """Sec. 7.3 ablations: each ablated asset is its own training run (same data, seed and schedule as ours)."""

    wrinkle: bool = True
    """Train and compare the asset without wrinkle maps (direct texture prediction, upsampled)."""
    no_wrinkle_overrides: list[str] = field(default_factory=lambda: ["model.wrinkle_maps=false"])
    """Training overrides of that run."""
    disentangle: bool = True
    """Train and compare the asset without expression/view disentanglement."""
    no_disentangle_overrides: list[str] = field(default_factory=lambda: ["loss.exp=0", "loss.view=0", "loss.cro=0"])
    """Training overrides of that run."""
    pose: bool = True
    """Train and compare the asset without the pose latent and augmentation."""
    no_pose_aug_overrides: list[str] = field(default_factory=lambda: [
        "augment.max_deg=0", "augment.max_trans=0", "loss.geo=0", "loss.pos=0", "model.z_pose=1"])
    """Training overrides of that run."""
    novel_views: list[tuple[float, float]] = field(default_factory=lambda: [(-55.0, 0.0), (55.0, 0.0), (0.0, 25.0)])
    """Input views not used in training, (azimuth, elevation) degrees like the training set's views."""
    rigid_fraction: float = 0.1
    """Mesh texels moving least in the truth over the frames count as rigid (jitter measure)."""
    crop_texels: int = 96
    """Side of the full-resolution texture crops compared for the wrinkle-map ablation (at the performer's map size)."""
    dynamic_fraction: float = 0.1
    """Texels of a test frame where the truth departs most from the neutral (static vs dynamic textures)."""


@dataclass(frozen=True)
class RelightConfig:
    """Relit comparisons."""

    frames: int = 2
    """Held-out frames relit (evenly spaced over the test split)."""
    size: int = 48
    """Image side of the relit renders, pixels."""
    spp: int = 32
    """Samples per pixel."""
    envmap_height: int = 32
    """Height of the procedural environment maps (width 2x)."""
    envmaps: list[str] = field(default_factory=list)
    """User .exr environment maps, in addition to the procedural ones."""
    olat_led: int = -1
    """LED of the OLAT condition (-1: the LED closest to the front camera's direction)."""
    novel_view: tuple[float, float] = (35.0, 10.0)
    """A novel view, (azimuth, elevation) degrees around the head."""
    dome: str = "fastage"
    """Dome preset of the dome patterns and the OLAT LED."""
    methods: list[str] = field(default_factory=lambda: ["ours", "ours_static_tex", "no_wrinkle_maps", "no_disentangle",
                                                          "no_pose_aug", "laine", "lombardi", "mean_shape"])
    """Methods rendered (a subset of diffcap.evaluation.predict.METHODS)."""


@dataclass(frozen=True)
class ProtocolConfig:
    """One evaluation protocol."""

    name: str = "tiny"
    """Name printed in the report."""
    small_data: bool = True
    """The report says its numbers are small-data numbers."""
    seed: int = 0
    """Seed of every training and render."""
    runtime_note: str = field(default="", metadata={"documentation": True})
    """Measured runtime, quoted in the report; documentation, not config (not in a run's
    config.toml, so updating it does not make a folder written from this version on refuse;
    folders written before it store the note and are refused once it changes)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Frames and training set."""
    asset: AssetConfig = field(default_factory=AssetConfig)
    """The asset under test."""
    laine: LaineConfig = field(default_factory=LaineConfig)
    """Laine et al. 2017 baseline."""
    lombardi: DAMConfig = field(default_factory=DAMConfig)
    """Lombardi et al. 2018 baseline."""
    ablation: AblationConfig = field(default_factory=AblationConfig)
    """Ablations."""
    relight: RelightConfig = field(default_factory=RelightConfig)
    """Relit comparisons."""


def load_protocol(name: str, overrides=()) -> ProtocolConfig:
    """``tiny`` / ``protocol_tiny`` / a .toml path (+ ``key=value`` overrides) -> ProtocolConfig."""
    try:
        preset_path(f"protocol_{name}", "eval")
        name = f"protocol_{name}"
    except ConfigError:
        pass
    cfg = from_dict(ProtocolConfig, resolve_preset(name, "eval", overrides), "eval")
    from .predict import METHODS

    bad = [m for m in cfg.relight.methods if m not in METHODS]
    if bad:
        raise ConfigError(f"eval.relight.methods: unknown {bad} (one of {', '.join(METHODS)})")
    return cfg
