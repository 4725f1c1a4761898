"""Sample bookkeeping of the fast renderer's ``led_sampling="unit"`` path (diffcap.capture.fast):
pixel strata, LED clusters, and the spread of compacted lanes back to a chunk's width."""
from __future__ import annotations

import math

import numpy as np


def strata(spp: int) -> tuple[int, int]:
    """(a, b), a * b = spp: the most nearly square grid of pixel strata (a columns, b >= 1 rows)."""
    b = max(d for d in range(1, int(math.isqrt(spp)) + 1) if spp % d == 0)
    return spp // b, b


def clusters(dome, lit: np.ndarray, led_sampling: str):
    """The lit LEDs in loop order and, for unit sampling, their clusters (start, size) as int arrays:
    the lit LEDs of one unit and one polarization group, contiguous."""
    if led_sampling == "all" or not len(lit):
        return lit, None
    key = dome.led_unit[lit].astype(np.int64) * (int(dome.led_group.max()) + 1) + dome.led_group[lit]
    order = np.argsort(key, kind="stable")
    lit = lit[order]
    _, start, size = np.unique(key[order], return_index=True, return_counts=True)
    return lit, (start, size)


def expander(mi, dr, sel, n_full):
    """A function that spreads per-lane values of the compacted lanes ``sel`` to ``n_full`` lanes (zeros elsewhere)."""
    def ex(a):
        out = dr.zeros(type(a), n_full)
        dr.scatter(out, a, sel)
        return out
    return ex
