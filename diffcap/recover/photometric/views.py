"""One high-speed camera's subframes of one frame, and the pattern stacks recovery reads.

A :class:`ViewCapture` holds the K subframes of a frame in schedule order (docs/NOTATION.md:
subframe k of frame f is exposed at its ``time_offset``). :func:`pattern_stacks` averages the two
exposures of every (pattern, group) of the palindromic schedule (their mean time is the interval
centre, so linear motion cancels to first order) into the (7, H, W, 3) cross and parallel stacks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...core.errors import InputError
from ...stage.schedule import subframes
from .samples import PATTERNS


@dataclass(frozen=True)
class ViewCapture:
    """Subframes of one camera for one frame.

    Fields:
        camera: the calibrated stage Camera (image size = the images' size).
        images: float32 (K, H, W, 3) linear subframes in schedule order (K = dome.subframes_per_frame).
        source: where the images came from (named in error messages).
    """

    camera: object
    images: np.ndarray
    source: str = "<memory>"


def check_view(view: ViewCapture, dome) -> None:
    """Raise InputError if the view's images do not fit the schedule or the camera, or hold NaN/Inf."""
    K = dome.subframes_per_frame
    a = view.images
    if a.ndim != 4 or a.shape[-1] != 3:
        raise InputError(f"{view.source}: subframes must be (K, H, W, 3), got {a.shape}")
    if a.shape[0] != K:
        raise InputError(f"{view.source}: {a.shape[0]} subframes, the schedule has {K}")
    if a.shape[1:3] != (view.camera.height, view.camera.width):
        raise InputError(f"{view.source}: images are {a.shape[2]}x{a.shape[1]} but camera {view.camera.name} "
                         f"is {view.camera.width}x{view.camera.height}")
    if not np.isfinite(a).all():
        k = int(np.nonzero(~np.isfinite(a).reshape(K, -1).all(1))[0][0])
        raise InputError(f"{view.source}: subframe {k} holds NaN/Inf")


def slots_of(dome, pattern: str, group: str) -> list[int]:
    """Schedule slots showing ``pattern`` through ``group``."""
    return [s.index for s in subframes(dome) if s.spec.pattern == pattern and s.spec.group == group]


def pattern_stacks(view_images: np.ndarray, dome, cross_group: str = "lat", parallel_group: str = "lon",
                   source: str = "<memory>") -> tuple[np.ndarray, np.ndarray]:
    """(cross, parallel): float32 (7, H, W, 3) each, the mean of each (pattern, group)'s exposures.

    Raises InputError naming the first (pattern, group) the schedule lacks.
    """
    out = []
    for g in (cross_group, parallel_group):
        stack = []
        for p in PATTERNS:
            ks = slots_of(dome, p, g)
            if not ks:
                raise InputError(f"{source}: the schedule has no subframe with pattern {p!r} in group {g!r}")
            stack.append(view_images[ks].mean(0) if len(ks) > 1 else view_images[ks[0]])
        out.append(np.stack(stack).astype(np.float32))
    return out[0], out[1]


def tracking_slots(dome) -> list[int]:
    """Slots of the full-on 'both' tracking subframes, in time order."""
    return [s.index for s in subframes(dome) if s.spec.role == "tracking"]
