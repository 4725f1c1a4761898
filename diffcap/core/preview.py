"""PNG previews a person can look at. Linear data goes through the sRGB transfer (colour-science).

All inputs are float arrays (H, W) or (H, W, 3) in *linear* units unless stated.
"""
from __future__ import annotations

import os
from pathlib import Path

import colour
import cv2
import numpy as np

from .atomic import atomic_path


def linear_to_srgb8(img: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear RGB (H, W, 3) or grey (H, W) -> uint8 sRGB, after multiplying by ``exposure``."""
    x = np.clip(np.asarray(img, np.float64) * exposure, 0.0, 1.0)
    return np.round(colour.cctf_encoding(x, function="sRGB") * 255.0).astype(np.uint8)


def auto_exposure(img: np.ndarray, mask: np.ndarray | None = None, percentile: float = 99.0) -> float:
    """Exposure that maps the given percentile of the (masked) luminance to 0.9."""
    x = np.asarray(img, np.float64)
    lum = x.mean(axis=-1) if x.ndim == 3 else x
    vals = lum[mask > 0] if mask is not None and mask.any() else lum.ravel()
    p = float(np.percentile(vals, percentile)) if vals.size else 0.0
    return 0.9 / p if p > 0 else 1.0


def write_png(path: str | os.PathLike, img8: np.ndarray) -> Path:
    """Write a uint8 (H, W) or (H, W, 3) RGB image atomically (channel order RGB)."""
    img8 = np.ascontiguousarray(img8)
    if img8.ndim == 3:
        img8 = img8[..., ::-1]
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(img8)):
            raise OSError(f"{path}: could not write PNG")
    return Path(path)


def normals_to_rgb8(n: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (H, W, 3) in [-1, 1] -> uint8 image via (n + 1) / 2 (no sRGB curve)."""
    out = np.round(np.clip((np.asarray(n) + 1.0) * 0.5, 0, 1) * 255).astype(np.uint8)
    if mask is not None:
        out[mask <= 0] = 0
    return out


def colormap8(x: np.ndarray, vmin: float, vmax: float, cmap: int = cv2.COLORMAP_VIRIDIS) -> np.ndarray:
    """Scalar map (H, W) -> uint8 RGB false colour between vmin and vmax."""
    t = np.clip((np.asarray(x, np.float64) - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    bgr = cv2.applyColorMap(np.round(t * 255).astype(np.uint8), cmap)
    return bgr[..., ::-1]


def contact_sheet(images: list[np.ndarray], cols: int, pad: int = 2, labels: list[str] | None = None) -> np.ndarray:
    """Tile uint8 RGB images of equal size into a grid (row-major); ``labels``: one caption per image,
    written in a strip above it."""
    if not images:
        raise ValueError("contact_sheet: no images")
    h, w = images[0].shape[:2]
    rows = (len(images) + cols - 1) // cols
    scale = max(0.35, min(1.0, w / 700.0))
    top = int(round(26 * scale)) if labels else 0
    sheet = np.zeros((rows * (h + pad + top) + pad, cols * (w + pad) + pad, 3), np.uint8)
    for i, im in enumerate(images):
        im = im if im.ndim == 3 else np.repeat(im[..., None], 3, axis=-1)
        r, c = divmod(i, cols)
        y, x = pad + r * (h + pad + top) + top, pad + c * (w + pad)
        sheet[y:y + h, x:x + w] = im
        if labels and i < len(labels):
            cv2.putText(sheet, str(labels[i]), (x + 4, y - max(4, top // 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                        (255, 255, 255), 1, cv2.LINE_AA)
    return sheet


def titled_grid(images: list[np.ndarray], cols: int, col_titles: list[str], row_titles: list[str], title: str,
                min_side: int = 160, pad: int = 4, tile_titles: list[str] | None = None) -> np.ndarray:
    """Tile uint8 RGB images of equal size (row-major, ``cols`` per row) under a title line, with a
    caption above each column and one left of each row (OpenCV text, readable at ``min_side``:
    smaller tiles are enlarged by pixel repetition); ``tile_titles`` labels each tile in its
    top-left corner, on a dark strip."""
    if not images:
        raise ValueError("titled_grid: no images")
    h, w = images[0].shape[:2]
    k = max(1, int(np.ceil(min_side / max(h, w))))
    h, w = h * k, w * k
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.45

    def text_w(t: str) -> int:
        return cv2.getTextSize(t, font, fs, 1)[0][0]

    left = max([text_w(t) for t in row_titles] + [0]) + 2 * pad
    head, cap = 26, 20
    rows = (len(images) + cols - 1) // cols
    sheet = np.full((head + cap + rows * (h + pad) + pad, left + cols * (w + pad) + pad, 3), 24, np.uint8)
    cv2.putText(sheet, title, (pad, 18), font, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    for c, t in enumerate(col_titles[:cols]):
        x = left + c * (w + pad)
        cv2.putText(sheet, t, (x + max(0, (w - text_w(t)) // 2), head + 14), font, fs, (230, 230, 230), 1, cv2.LINE_AA)
    for i, im in enumerate(images):
        im = im if im.ndim == 3 else np.repeat(im[..., None], 3, axis=-1)
        r, c = divmod(i, cols)
        y, x = head + cap + r * (h + pad), left + c * (w + pad)
        sheet[y:y + h, x:x + w] = np.repeat(np.repeat(im, k, 0), k, 1)
        if tile_titles and i < len(tile_titles) and tile_titles[i]:
            t = tile_titles[i]
            sheet[y:y + 16, x:x + min(w, text_w(t) + 2 * pad)] = 0
            cv2.putText(sheet, t, (x + pad, y + 12), font, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    for r, t in enumerate(row_titles[:rows]):
        cv2.putText(sheet, t, (pad, head + cap + r * (h + pad) + h // 2), font, fs, (230, 230, 230), 1, cv2.LINE_AA)
    return sheet
