"""One lighting condition as data (:class:`LightSpec`): what lit an image, or what to relight under.

A pure record (no Mitsuba): ``diffcap.asset.renderer.light_entries`` turns it into scene-dict
entries, and a training set stores the lights that lit its crops as these records
(``lights.json``, docs/TRAINING_SET.md; read and written by ``diffcap.dataset.layout``).

=========  =====================================================================================
kind       meaning
=========  =====================================================================================
envmap     an HDR lat-long EXR (``path``), Mitsuba ``envmap`` (+y up), radiance times ``scale``
point      a point light at ``position`` (metres) of intensity ``intensity`` (W/sr)
area       a square one-sided area light of side ``size`` at ``position`` facing the origin,
           radiance ``intensity`` (W/(sr m^2))
dome       the dome's LEDs lit with a schedule pattern (``pattern``, ``group``)
olat       one dome LED (``led``)
=========  =====================================================================================
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

LIGHT_KINDS = ("envmap", "point", "area", "dome", "olat")


@dataclass(frozen=True)
class LightSpec:
    """One lighting condition (see the module table)."""

    kind: Literal["envmap", "point", "area", "dome", "olat"]
    """Which light."""
    name: str = ""
    """Label in reports (default: derived from the kind)."""
    path: str = ""
    """envmap: an EXR file with R, G, B channels (lat-long, row 0 = zenith)."""
    scale: float = 1.0
    """Multiplier of the light's radiance (every kind)."""
    position: tuple[float, float, float] = (0.0, 0.3, 1.0)
    """point / area: world position, metres."""
    intensity: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """point: W/sr; area: radiance W/(sr m^2)."""
    size: float = 0.3
    """area: side of the square, metres."""
    pattern: str = "full"
    """dome: a schedule pattern (full, gx, ..., olat:<unit>)."""
    group: str = "both"
    """dome: polarization group lit (a group name or both)."""
    led: int = 0
    """olat: LED index."""

    def __post_init__(self):
        if self.kind not in LIGHT_KINDS:
            raise ValueError(f"light kind {self.kind!r} is not one of {', '.join(LIGHT_KINDS)}")
        if self.kind == "envmap" and not self.path:
            raise ValueError("an envmap light needs path = an .exr file")

    @property
    def label(self) -> str:
        if self.name:
            return self.name
        if self.kind == "envmap":
            return f"env_{Path(self.path).stem}"
        if self.kind == "dome":
            return f"dome_{self.pattern.replace(':', '')}_{self.group}"
        if self.kind == "olat":
            return f"olat{self.led:04d}"
        return self.kind

    @property
    def needs_dome(self) -> bool:
        """True for the kinds rendered from the dome's LEDs (dome, olat)."""
        return self.kind in ("dome", "olat")
