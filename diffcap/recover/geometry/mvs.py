"""Multi-view stereo on the full-on machine-vision images: rectified neighbouring pairs, OpenCV
semi-global matching, and fusion of the pair depths into one point cloud with normals.

Pairs: cameras of the same rig row (same elevation) that are neighbours in yaw, left to right
(the left camera has the smaller image-x position seen from the pair). Rectification uses
``cv2.stereoRectify`` for the rotations; the new principal points are then moved so that the
head centre (world origin) lands at the centre of both rectified images (convergent cameras
20 degrees apart would otherwise push the face out of frame), so a disparity ``d`` means

    Z = -f Tx / (d - (cx1 - cx2))        (rectified frame of the left camera)

with ``f``, ``Tx`` from the rectified projection matrices. Disparities come from
``cv2.StereoSGBM`` (with its left-right check and uniqueness test) on the 8-bit sRGB luminance;
the search range is set from the depth range ``[Z0 - depth_margin, Z0 + depth_margin]`` around
the head centre's depth ``Z0``. Fusion keeps points seen in the foreground mask of at least
``min_views`` cameras with a consistent depth, then estimates normals by PCA over ``k``
neighbours (scipy cKDTree), oriented toward the cameras that saw them.

Arrays: images float32 (V, H, W, 3) linear RGB; masks float32 (V, H, W) in [0, 1]; points
float64 (P, 3) world metres; normals float64 (P, 3) unit.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ...core.errors import InputError
from ...core.preview import linear_to_srgb8


@dataclass(frozen=True)
class MVSConfig:
    """Stereo matching and fusion settings (pixels are those of the images passed in)."""

    block_size: int = 5
    """SGBM matching block side (odd)."""
    uniqueness: int = 5
    """SGBM uniqueness ratio, percent."""
    lr_max_diff: int = 1
    """SGBM left-right consistency tolerance, pixels."""
    speckle_window: int = 50
    """SGBM speckle filter window (0 = off)."""
    speckle_range: int = 2
    """SGBM speckle filter disparity range."""
    depth_margin: float = 0.2
    """Half-width of the searched depth range around the head centre, metres."""
    mask_threshold: float = 0.95
    """A pixel is foreground if its mask coverage exceeds this."""
    mask_erode: int = 2
    """Foreground masks are eroded by this many pixels before matching (silhouette edges)."""
    consistency: float = 0.002
    """Fusion: a point must agree with another pair's depth within this many metres..."""
    min_views: int = 2
    """...in at least this many other cameras' depth maps (0 = no check)."""
    voxel: float = 0.0015
    """Fusion voxel size for averaging, metres (0 = no voxel averaging)."""
    normal_k: int = 16
    """Neighbours for the PCA normal estimate."""
    exposure: float = 0.0
    """Exposure before 8-bit conversion; 0 = auto (99th percentile of the foreground to 0.9)."""


@dataclass(frozen=True)
class PairDepth:
    """One rectified pair's result in world coordinates (left camera ``left``).

    Fields:
        left, right: camera indices into the view list.
        points: float64 (P, 3) world metres; pixels: int (P, 2) (row, col) in the left *original*
            image the point projects to.
    """

    left: int
    right: int
    points: np.ndarray
    pixels: np.ndarray


@dataclass(frozen=True)
class PointCloud:
    """A fused point cloud.

    Fields:
        points: float64 (P, 3) world metres; normals: float64 (P, 3) unit, pointing outward
            (toward the cameras); views: int (P,) number of cameras that confirmed the point.
    """

    points: np.ndarray
    normals: np.ndarray
    views: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


def neighbour_pairs(cameras) -> list[tuple[int, int]]:
    """(left, right) index pairs of cameras in the same row (equal camera height) adjacent in azimuth."""
    centres = np.array([c.center for c in cameras])
    if len(cameras) < 2:
        raise InputError(f"multi-view stereo needs >= 2 cameras, got {len(cameras)}")
    rows: dict[float, list[int]] = {}
    for i, c in enumerate(centres):
        rows.setdefault(round(float(c[1]), 4), []).append(i)
    pairs = []
    for ids in rows.values():
        az = np.arctan2(centres[ids, 0], centres[ids, 2])
        order = [ids[k] for k in np.argsort(az)]
        pairs += list(zip(order[:-1], order[1:]))
    return pairs


def _gray8(img: np.ndarray, exposure: float) -> np.ndarray:
    lum = img @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    return linear_to_srgb8(lum, exposure)


def _rectify(cam1, cam2, size):
    """Rectifying rotations and centred projection matrices for a left/right pair."""
    R = cam2.R @ cam1.R.T
    T = cam2.t - R @ cam1.t
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(cam1.K, cam1.dist, cam2.K, cam2.dist, size, R, T.reshape(3, 1), alpha=0)
    w, h = size
    out = []
    for cam, Rr, P in ((cam1, R1, P1), (cam2, R2, P2)):
        c = Rr @ cam.t  # the world origin in the rectified camera frame: Rr (R 0 + t)
        f = P[0, 0]
        Pn = P.copy()
        Pn[0, 2] = (w - 1) / 2.0 - f * c[0] / c[2]
        Pn[1, 2] = (h - 1) / 2.0 - f * c[1] / c[2]
        out.append((Rr, Pn, c[2]))
    (R1, P1, z0), (R2, P2, _) = out
    P2[1, 2] = P1[1, 2]  # same rows (the origin's rectified y/z agree up to round-off)
    return R1, P1, R2, P2, z0


def pair_depth(images: np.ndarray, masks: np.ndarray, cameras, left: int, right: int,
               cfg: MVSConfig = MVSConfig(), exposure: float | None = None) -> PairDepth:
    """Disparity of one rectified pair by SGBM, back-projected to world points of the left view."""
    c1, c2 = cameras[left], cameras[right]
    h, w = images.shape[1:3]
    R1, P1, R2, P2, z0 = _rectify(c1, c2, (w, h))
    f, Tx = P1[0, 0], P2[0, 3] / P2[0, 0]
    off = P1[0, 2] - P2[0, 2]
    maps = [cv2.initUndistortRectifyMap(c.K, c.dist, Rr, P[:, :3], (w, h), cv2.CV_32FC1)
            for c, Rr, P in ((c1, R1, P1), (c2, R2, P2))]
    exp = exposure if exposure is not None else 1.0
    g = [cv2.remap(_gray8(images[i], exp), mx, my, cv2.INTER_LINEAR) for i, (mx, my) in zip((left, right), maps)]
    fg = []
    kern = np.ones((2 * cfg.mask_erode + 1,) * 2, np.uint8) if cfg.mask_erode > 0 else None
    for i, (mx, my) in zip((left, right), maps):
        m = (cv2.remap(masks[i].astype(np.float32), mx, my, cv2.INTER_LINEAR) > cfg.mask_threshold).astype(np.uint8)
        fg.append(cv2.erode(m, kern) if kern is not None else m)
    zlo, zhi = max(z0 - cfg.depth_margin, 1e-3), z0 + cfg.depth_margin
    dmax = -f * Tx / zlo + off
    dmin = -f * Tx / zhi + off
    lo = int(np.floor(min(dmin, dmax))) - 2
    num = int(np.ceil((abs(dmax - dmin) + 4) / 16.0)) * 16
    bs = cfg.block_size
    sgbm = cv2.StereoSGBM_create(minDisparity=lo, numDisparities=num, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
                                 disp12MaxDiff=cfg.lr_max_diff, uniquenessRatio=cfg.uniqueness,
                                 speckleWindowSize=cfg.speckle_window, speckleRange=cfg.speckle_range,
                                 mode=cv2.STEREO_SGBM_MODE_HH)
    disp = sgbm.compute(g[0], g[1]).astype(np.float32) / 16.0
    valid = (disp > lo) & (fg[0] > 0)
    ys, xs = np.nonzero(valid)
    d = disp[ys, xs]
    # the matched right pixel must be foreground too
    xr = np.round(xs - d).astype(int)
    ok = (xr >= 0) & (xr < w)
    ok[ok] &= fg[1][ys[ok], xr[ok]] > 0
    ys, xs, d = ys[ok], xs[ok], d[ok]
    Z = -f * Tx / (d - off)
    X = (xs - P1[0, 2]) * Z / f
    Y = (ys - P1[1, 2]) * Z / P1[1, 1]
    Xr = np.stack([X, Y, Z], axis=1)
    Xc = Xr @ R1  # rectified -> left camera frame (R1^T applied on the right)
    Xw = (Xc - c1.t) @ c1.R
    uv = c1.project(Xw) if len(Xw) else np.zeros((0, 2))
    pix = np.stack([np.round(uv[:, 1]), np.round(uv[:, 0])], axis=1).astype(int)
    keep = (Z > zlo) & (Z < zhi) & (pix[:, 0] >= 0) & (pix[:, 0] < h) & (pix[:, 1] >= 0) & (pix[:, 1] < w)
    return PairDepth(left, right, Xw[keep], pix[keep])


def _depth_maps(pairs: list[PairDepth], cameras, shape) -> list[np.ndarray]:
    """Per camera: the nearest camera-frame depth of the points of pairs it is the left view of."""
    h, w = shape
    out = [np.full((h, w), np.inf) for _ in cameras]
    for p in pairs:
        z = cameras[p.left].to_camera(p.points)[:, 2]
        np.minimum.at(out[p.left], (p.pixels[:, 0], p.pixels[:, 1]), z)
    return out


def fuse(pairs: list[PairDepth], cameras, masks: np.ndarray, cfg: MVSConfig = MVSConfig()) -> PointCloud:
    """Fuse pair depths: multi-view depth consistency, voxel averaging, PCA normals.

    A point is kept if it projects into the foreground of every camera that faces it within the
    image and agrees (|dz| < ``consistency``) with at least ``min_views`` other cameras' pair depth
    maps (its own camera excluded).
    """
    if not pairs or sum(len(p.points) for p in pairs) == 0:
        raise InputError("multi-view stereo found no valid disparities (textureless images, wrong calibration, "
                         "or the face outside the depth range)")
    h, w = masks.shape[1:3]
    dmaps = _depth_maps(pairs, cameras, (h, w))
    pts = np.concatenate([p.points for p in pairs])
    own = np.concatenate([np.full(len(p.points), p.left) for p in pairs])
    support = np.zeros(len(pts), int)
    for ci, cam in enumerate(cameras):
        xc = cam.to_camera(pts)
        uvw = xc @ cam.K.T  # distortion-free stage lenses (the calibration's dist is checked below)
        zz = np.where(xc[:, 2] > 1e-9, uvw[:, 2], 1.0)
        c = np.round(uvw[:, 0] / zz).astype(int)
        r = np.round(uvw[:, 1] / zz).astype(int)
        inside = (xc[:, 2] > 0) & (r >= 0) & (r < h) & (c >= 0) & (c < w)
        # silhouette check: a point inside a view must lie on its foreground
        inside_idx = np.nonzero(inside)[0]
        bg = masks[ci][r[inside_idx], c[inside_idx]] < 0.5
        support[inside_idx[bg]] -= 1000
        zref = dmaps[ci][r[inside_idx], c[inside_idx]]
        agree = (np.abs(zref - xc[inside_idx, 2]) < cfg.consistency) & (own[inside_idx] != ci)
        support[inside_idx[agree]] += 1
    keep = support >= cfg.min_views
    pts, support = pts[keep], support[keep]
    if len(pts) < 10:
        raise InputError(f"multi-view stereo: only {len(pts)} points passed the consistency check")
    if cfg.voxel > 0:
        key = np.floor(pts / cfg.voxel).astype(np.int64)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        acc = np.zeros((len(cnt), 3))
        np.add.at(acc, inv, pts)
        sup = np.zeros(len(cnt), int)
        np.maximum.at(sup, inv, support)
        pts, support = acc / cnt[:, None], sup
    normals = estimate_normals(pts, np.array([c.center for c in cameras]), cfg.normal_k)
    return PointCloud(pts, normals, support)


def estimate_normals(points: np.ndarray, centres: np.ndarray, k: int = 16) -> np.ndarray:
    """PCA normals float64 (P, 3) of ``points`` (P, 3), each flipped to face the mean camera centre."""
    k = int(min(max(k, 3), len(points)))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("pki,pkj->pij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    view = centres.mean(axis=0)[None, :] - points
    n *= np.sign(np.einsum("pi,pi->p", n, view))[:, None] + (np.einsum("pi,pi->p", n, view) == 0)[:, None]
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def reconstruct(images: np.ndarray, masks: np.ndarray, cameras, cfg: MVSConfig = MVSConfig(),
                pairs: list[tuple[int, int]] | None = None) -> PointCloud:
    """Images of one frame from V calibrated cameras -> fused point cloud with normals.

    Args:
        images: float32 (V, H, W, 3) linear RGB; masks: float32 (V, H, W) foreground coverage.
        cameras: V stage cameras (their K must match the image size).
        pairs: (left, right) index pairs; default :func:`neighbour_pairs`.

    Raises:
        InputError: shapes disagree, NaN/Inf, or no points survive.
    """
    images = np.asarray(images, np.float32)
    masks = np.asarray(masks, np.float32)
    if images.ndim != 4 or images.shape[-1] != 3 or masks.shape != images.shape[:3]:
        raise InputError(f"MVS: images {images.shape} / masks {masks.shape} must be (V, H, W, 3) / (V, H, W)")
    if len(cameras) != images.shape[0]:
        raise InputError(f"MVS: {images.shape[0]} images but {len(cameras)} cameras")
    for c in cameras:
        if (c.width, c.height) != (images.shape[2], images.shape[1]):
            raise InputError(f"MVS: camera {c.name} is {c.width}x{c.height} but images are "
                             f"{images.shape[2]}x{images.shape[1]}")
    if not np.isfinite(images).all():
        raise InputError("MVS: images hold NaN/Inf")
    if any(np.any(c.dist != 0) for c in cameras):
        raise InputError("MVS: lens distortion is not supported (the stage cameras are distortion-free)")
    exposure = cfg.exposure
    if exposure <= 0:
        fgv = images[masks > cfg.mask_threshold]
        p = float(np.percentile(fgv.mean(axis=1), 99)) if fgv.size else 1.0
        exposure = 0.9 / max(p, 1e-6)
    prs = pairs if pairs is not None else neighbour_pairs(cameras)
    depths = [pair_depth(images, masks, cameras, a, b, cfg, exposure) for a, b in prs]
    return fuse(depths, cameras, masks, cfg)
