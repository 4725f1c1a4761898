"""Facial regions from the 68 Multi-PIE landmarks, as smooth weights over 3D positions.

Landmark numbering (0-based): 0-16 jaw line, 17-21 and 22-26 brows, 27-30 nose bridge,
31-35 nostrils, 36-41 and 42-47 eyes, 48-59 outer lips, 60-67 inner lips. In the ICT model
indices 36 and 45 are the eyes' outer corners on -x and +x. Weights are Gaussians of the 3D
distance to the region's anchor points (metres), combined with max, in [0, 1].
"""
from __future__ import annotations

import numpy as np

REGION_NAMES = ("brows", "lips", "nose", "cheeks", "forehead", "chin", "tzone", "crows_feet", "nasolabial",
                "glabella", "under_eyes")


def _densify(points: np.ndarray, k: int = 4) -> np.ndarray:
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        t = np.linspace(0, 1, k + 1)[1:, None]
        out.append(a + t * (b - a))
    return np.concatenate(out)


def anchors(lm: np.ndarray) -> dict[str, tuple[np.ndarray, float]]:
    """Region name -> (anchor points float64 (P, 3) metres, Gaussian sigma metres) from landmarks (68, 3)."""
    lm = np.asarray(lm, np.float64)
    up = np.array([0.0, 1.0, 0.0])
    brow_mid = 0.5 * (lm[19] + lm[24])
    eye_w = np.linalg.norm(lm[45] - lm[36])
    s = eye_w / 0.09  # scale relative to a typical outer-eye-corner distance of 9 cm
    cheeks = []
    for eye, jaw, mouth in ((40, 3, 48), (47, 13, 54)):
        cheeks.append(0.45 * lm[eye] + 0.3 * lm[jaw] + 0.25 * lm[mouth])
    nasolabial = []
    for nost, corner in ((31, 48), (35, 54)):
        nasolabial.append(_densify(np.stack([lm[nost], lm[corner]]), 6))
    out = {
        "brows": (np.concatenate([_densify(lm[17:22]), _densify(lm[22:27])]), 0.006 * s),
        "lips": (np.concatenate([_densify(lm[48:60][list(range(12)) + [0]], 2), lm[60:68]]), 0.0045 * s),
        "nose": (np.concatenate([_densify(lm[27:31], 3), lm[31:36]]), 0.008 * s),
        "cheeks": (np.stack(cheeks), 0.018 * s),
        "forehead": (np.stack([brow_mid + 0.035 * s * up, brow_mid + 0.035 * s * up + 0.025 * s * np.array([1, 0, 0]),
                               brow_mid + 0.035 * s * up - 0.025 * s * np.array([1, 0, 0])]), 0.02 * s),
        "chin": (np.stack([lm[8] + 0.012 * s * up]), 0.011 * s),
        "crows_feet": (np.stack([lm[36] + np.array([-0.012 * s, 0, -0.006 * s]),
                                 lm[45] + np.array([0.012 * s, 0, -0.006 * s])]), 0.009 * s),
        "nasolabial": (np.concatenate(nasolabial), 0.006 * s),
        "glabella": (np.stack([0.5 * (lm[21] + lm[22]) + 0.004 * s * up]), 0.008 * s),
        "under_eyes": (np.stack([lm[40] - 0.008 * s * up, lm[47] - 0.008 * s * up]), 0.008 * s),
    }
    return out


def region_weights(points: np.ndarray, lm: np.ndarray, names=REGION_NAMES) -> dict[str, np.ndarray]:
    """Weights float32 (...,) in [0, 1] of 3D points (..., 3) for each region (``tzone`` =
    max of forehead, nose and chin)."""
    pts = np.asarray(points, np.float64)
    flat = pts.reshape(-1, 3)
    out = {}
    anc = anchors(lm)
    for name in names:
        if name == "tzone":
            continue
        a, sigma = anc[name]
        d2 = np.full(len(flat), np.inf)
        for chunk in np.array_split(np.arange(len(flat)), max(1, len(flat) // 65536)):
            d2[chunk] = ((flat[chunk, None, :] - a[None]) ** 2).sum(-1).min(1)
        out[name] = np.exp(-0.5 * d2 / sigma ** 2).astype(np.float32).reshape(pts.shape[:-1])
    if "tzone" in names:
        out["tzone"] = np.maximum(np.maximum(out["forehead"], out["nose"]), out["chin"])
    return out
