"""Optional alignment of the subframes to the reference time by optical flow (Wilson et al. 2010).

The pattern subframes are lit differently from each other, so flow is never computed between
them: it is computed between the full-on *tracking* subframes (identical lighting), from the
reference slot (the machine-vision slot, when the geometry is captured) to every other tracking
slot, and the displacement of a pattern subframe is interpolated linearly in time between the
tracking slots around it (extrapolated past the last one). Each subframe is then resampled at
``x + d_k(x)`` so that pixel x shows, in every subframe, the surface point it shows at the
reference time.

Methods: ``dis`` (OpenCV's DIS, fast, default), ``deepflow`` and ``tvl1`` (OpenCV contrib
``optflow``: slower, better on large low-texture motion), ``none``.
"""
from __future__ import annotations

import cv2
import numpy as np

from ...core.errors import ConfigError
from .views import tracking_slots

METHODS = ("none", "dis", "deepflow", "tvl1")


_MEAN = np.full((1, 3), 1.0 / 3.0, np.float32)


def channel_mean(img: np.ndarray) -> np.ndarray:
    """Linear RGB (H, W, 3) -> float32 (H, W), the mean of the three channels (one pass, OpenCV)."""
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"channel_mean: expected an (H, W, 3) image, got shape {img.shape}")
    return cv2.transform(np.ascontiguousarray(img, np.float32), _MEAN)


def to_gray8(img: np.ndarray, scale: float) -> np.ndarray:
    """Linear RGB (H, W, 3) -> uint8 grey with a sqrt tone curve (flow methods want 8-bit input)."""
    g = channel_mean(img)
    g *= np.float32(scale)
    np.clip(g, 0, 1, out=g)
    np.sqrt(g, out=g)
    g *= np.float32(255.0)
    g += np.float32(0.5)
    return g.astype(np.uint8)  # in [0.5, 255.5]: truncation rounds to the nearest level


def _engine(method: str):
    if method == "dis":
        e = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        e.setFinestScale(0)
        return e.calc
    if method == "deepflow":
        e = cv2.optflow.createOptFlow_DeepFlow()
        return e.calc
    if method == "tvl1":
        e = cv2.optflow.DualTVL1OpticalFlow_create()
        return e.calc
    raise ConfigError(f"flow.method: unknown method {method!r} (one of {', '.join(METHODS)})")


def flows_from_gray(gray: dict[int, np.ndarray], method: str = "dis", ref: int = 0,
                    scale: float = 1.0) -> dict[int, np.ndarray]:
    """Flow float32 (H, W, 2) from the reference slot's uint8 image to every other tracking slot's.

    ``scale`` < 1 computes the flow on images resized by it (area filter) and brings it back to
    full size (bilinear, displacements divided by the scale): head motion is smooth, and DIS on a
    4096 x 2304 pair takes about 4 s here against about 0.3 s at 1/4 size.
    """
    if not 0 < scale <= 1:
        raise ConfigError(f"flow.scale must be in (0, 1], got {scale}")
    calc = _engine(method)
    g_ref = gray[ref]
    H, W = g_ref.shape
    size = (max(8, int(round(W * scale))), max(8, int(round(H * scale))))
    small = scale < 1 and size != (W, H)

    def flow(g):
        if not small:
            return calc(g_ref, g, None).astype(np.float32)
        f = calc(cv2.resize(g_ref, size, interpolation=cv2.INTER_AREA), cv2.resize(g, size, interpolation=cv2.INTER_AREA), None)
        f = cv2.resize(f, (W, H), interpolation=cv2.INTER_LINEAR)
        f[..., 0] *= np.float32(W / size[0])
        f[..., 1] *= np.float32(H / size[1])
        return f.astype(np.float32)

    return {s: (np.zeros((H, W, 2), np.float32) if s == ref else flow(g)) for s, g in gray.items()}


def reference_slot(dome, ref_slot: int | None = None) -> int:
    """The alignment target: the machine-vision slot (when the geometry is captured) unless given."""
    slots = tracking_slots(dome)
    ref = dome.config.timing.machine_vision_slot if ref_slot is None else ref_slot
    if ref not in slots:
        raise ConfigError(f"flow reference slot {ref} is not a tracking slot ({slots})")
    return ref


def tracking_flows(images: np.ndarray, dome, method: str = "dis", ref_slot: int | None = None,
                   flow_scale: float = 1.0) -> dict[int, np.ndarray]:
    """Flow float32 (H, W, 2) from the reference slot to every tracking slot (pixel offsets x, y)."""
    ref = reference_slot(dome, ref_slot)
    scale = 1.0 / max(float(np.percentile(channel_mean(images[ref]), 99.5)), 1e-12)
    return flows_from_gray({s: to_gray8(images[s], scale) for s in tracking_slots(dome)}, method, ref, flow_scale)


def _bracket(slots, dome, k: int) -> tuple[int, int, float]:
    """(a, b, f): slot k's time is (1 - f) t_a + f t_b, a and b the tracking slots around k (the last
    two past the last one, the first two before the first)."""
    from ...stage.schedule import subframes

    times = {s.index: s.time_offset for s in subframes(dome)}
    tslots = sorted(slots)
    after = [t for t in tslots if t > k]
    before = [t for t in tslots if t < k]
    if before and after:
        a, b = before[-1], after[0]
    elif len(before) >= 2:  # past the last tracking slot: extrapolate
        a, b = before[-2], before[-1]
    else:
        a, b = after[0], after[1]
    return a, b, (times[k] - times[a]) / (times[b] - times[a])


def slot_displacement(flows: dict[int, np.ndarray], dome, k: int) -> np.ndarray:
    """Displacement float32 (H, W, 2) of slot k, linear in time between the tracking slots around it."""
    if k in flows:
        return flows[k]
    a, b, f = _bracket(flows, dome, k)
    return ((1.0 - f) * flows[a] + f * flows[b]).astype(np.float32)


def subframe_flows(flows: dict[int, np.ndarray], dome) -> list[np.ndarray]:
    """Per-slot displacement float32 (H, W, 2) for every slot of the schedule."""
    return [slot_displacement(flows, dome, k) for k in range(dome.subframes_per_frame)]


def _grid(H: int, W: int) -> np.ndarray:
    """Pixel positions float32 (H, W, 2): (x, y) of every pixel."""
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return np.stack([gx, gy], -1)


def warp(img: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """Resample img (H, W, C) at x + disp(x) (bilinear, edge-replicated)."""
    return resample(img, _grid(*disp.shape[:2]) + disp)


def to_positions(flows: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """The tracking slots' displacements turned, in place, into the positions x + d(x) that
    :func:`resample` reads (the same dict: no second copy of the fields)."""
    grid = None
    for d in flows.values():
        if grid is None or grid.shape != d.shape:
            grid = _grid(*d.shape[:2])
        d += grid
    return flows


def slot_positions(positions: dict[int, np.ndarray], dome, k: int) -> np.ndarray:
    """Positions float32 (H, W, 2) of slot k (:func:`to_positions` of the tracking slots), linear in
    time between the tracking slots around it, as :func:`slot_displacement` interpolates the
    displacements (the grid's part of the two terms adds back to the grid): one pass, no grid."""
    if k in positions:
        return positions[k]
    a, b, f = _bracket(positions, dome, k)
    return cv2.addWeighted(positions[a], 1.0 - f, positions[b], f, 0.0)


def resample(img: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """img (H, W, C) read at ``positions`` float32 (H, W, 2) (bilinear, edge-replicated)."""
    return cv2.remap(np.ascontiguousarray(img, np.float32), positions, None, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def align_subframes(images: np.ndarray, dome, method: str = "dis", ref_slot: int | None = None,
                    flow_scale: float = 1.0) -> np.ndarray:
    """Subframes float32 (K, H, W, 3) resampled to the reference time (``method='none'``: unchanged)."""
    if method == "none":
        return images
    if method not in METHODS:
        raise ConfigError(f"flow.method: unknown method {method!r} (one of {', '.join(METHODS)})")
    disp = subframe_flows(tracking_flows(images, dome, method, ref_slot, flow_scale), dome)
    return np.stack([warp(images[k], disp[k]) if np.abs(disp[k]).max() > 0 else images[k]
                     for k in range(len(images))]).astype(np.float32)
