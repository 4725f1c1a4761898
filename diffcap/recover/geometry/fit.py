"""Fit the face model (ICT template) to a fused point cloud; every result keeps the template's
vertex order.

Model (docs/NOTATION.md, world metres): ``x_v = R (n_v + B_v c) + t`` with the neutral ``n``,
the identity and expression bases stacked in ``B`` (identity coefficients a, then expression
weights w: c = [a, w]) and the rigid pose (R, t) about the head centre. The fit alternates, for
the model's fitting vertices (ICT ``idx_to_fitting_verts``; the face part for other models):

0. visibility: only fitting vertices that the start shape (posed, teeth and eyes included)
   shows to at least two cameras take part (z-buffer test, :func:`visible_counts`);
1. correspondences: each vertex's nearest cloud point (scipy cKDTree), kept if closer than a
   threshold that shrinks from ``max_dist`` to ``min_dist`` and if the normals agree;
2. rigid step: linearised point-to-plane ICP (6 x 6 normal equations, Chen and Medioni);
3. coefficient step: point-to-plane linear least squares in c with Tikhonov regularisation and
   the expression weights bounded to [0, 1] and an L1 penalty on them that decays from
   ``l1_start`` to ``l1_expression`` (``scipy.optimize.lsq_linear``, BVLS); identity or
   expression can be frozen (a sequence shares the neutral frame's identity; the neutral frame
   has zero weights). Without the visibility test and the L1 schedule, an open mouth converged
   to a wrong blend (lips pulled shut onto the teeth by mouthClose + mouthShrugLower: 3.4 mm
   mean, 21 mm p95 on the face region instead of 0.5 / 1.0 mm).

The rigid alignment starts from the given pose (identity: the performer's head sits at the
dome centre) or from the previous frame; no image landmarks are detected (no offline detector),
so a head far from the dome centre or turned by more than ~15 degrees at the first frame needs
an ``init_pose``. A final non-rigid refinement moves each fitting
vertex along its normal by a displacement that follows the point-to-plane residuals under a
graph-Laplacian smoothness prior (one sparse solve; a normal-constrained variant of non-rigid
ICP), which captures detail the linear model lacks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import lsq_linear
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ...core.errors import InputError
from ...core.structures import Mesh, vertex_normals
from .mvs import PointCloud


@dataclass(frozen=True)
class FitConfig:
    """Template fitting settings."""

    iterations: int = 30
    """Alternations of correspondence / rigid / coefficient steps."""
    max_dist: float = 0.02
    """Correspondence distance threshold at the first iteration, metres."""
    min_dist: float = 0.003
    """Correspondence distance threshold at the last iteration, metres."""
    normal_dot: float = 0.5
    """Minimum cosine between a vertex normal and its cloud point's normal."""
    reg_identity: float = 1e-9
    """Tikhonov weight on identity coefficients, m^2 (a coefficient of 1 costs as much as this mean
    squared point-to-plane residual)."""
    reg_expression: float = 1e-9
    """Tikhonov weight on expression weights, m^2."""
    l1_expression: float = 1e-8
    """L1 (sparsity) weight on the non-negative expression weights at the last iteration, m^2
    per unit weight: a few active shapes instead of an equivalent blend of many."""
    l1_start: float = 3e-6
    """L1 weight at the first iteration; it decays geometrically to ``l1_expression``. A strong
    start keeps the fit out of the wrong basin (e.g. lips pulled shut onto the teeth seen
    through an open mouth), the weak end removes the shrinkage bias."""
    visibility: bool = True
    """Match only fitting vertices that the start shape shows to at least ``min_visible_views``
    cameras (z-buffer of the posed start mesh, teeth and eyes included): hidden inner-lip
    vertices would otherwise latch onto the teeth."""
    min_visible_views: int = 2
    """Cameras that must see a vertex (with ``visibility``)."""
    visibility_tol: float = 0.002
    """A vertex is seen if it lies within this many metres of the z-buffer depth."""
    refine: bool = False
    """Run the non-rigid per-vertex refinement after the model fit (off by default: on clouds of
    model-generated faces it adds 0.03-0.1 mm; it is for detail outside the linear model)."""
    refine_smooth: float = 4.0
    """Laplacian weight of the refinement (larger = smoother displacements)."""
    refine_max: float = 0.003
    """Refinement displacements are clipped to +-this many metres."""


@dataclass(frozen=True)
class FitResult:
    """One fitted frame.

    Fields:
        positions: float32 (N, 3) world metres, template vertex order (all N vertices).
        R: float64 (3, 3), t: float64 (3,): the model pose, ``x = R p_model + t``.
        identity: float32 (M,) identity coefficients; weights: float32 (E,) expression weights.
        rms: float, final point-to-plane RMS residual over matched vertices, metres.
        matched: int, matched fitting vertices at the last iteration.
    """

    positions: np.ndarray
    R: np.ndarray
    t: np.ndarray
    identity: np.ndarray
    weights: np.ndarray
    rms: float
    matched: int


def fitting_vertices(model) -> np.ndarray:
    """int64 vertex ids used for fitting: ICT's ``idx_to_fitting_verts`` if the model folder has them,
    else the vertices of the model's ``face`` part."""
    from .pose import model_vertex_sets

    sets = model_vertex_sets(model)
    if "fitting" in sets:
        return sets["fitting"]
    return model.part_vertices("face") if "face" in model.parts else np.arange(model.n_vertices)


def _rigid_step(x: np.ndarray, q: np.ndarray, n: np.ndarray, w: np.ndarray):
    """Point-to-plane rigid update (dR, dt) moving x toward the planes (q, n)."""
    c = x.mean(axis=0)
    xc = x - c
    A = np.concatenate([np.cross(xc, n), n], axis=1)
    b = np.einsum("pi,pi->p", n, q - x)
    Aw = A * w[:, None]
    H = A.T @ Aw + 1e-9 * np.eye(6)
    s = np.linalg.solve(H, Aw.T @ b)
    dR = Rotation.from_rotvec(s[:3]).as_matrix()
    dt = c + s[3:] - dR @ c
    return dR, dt


def _bounded_lsq(A: np.ndarray, b: np.ndarray, reg: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 l1: np.ndarray | None = None, fixed: np.ndarray | None = None,
                 c0: np.ndarray | None = None) -> np.ndarray:
    """argmin |A c - b|^2 / P + sum reg c^2 + sum l1 c with lo <= c <= hi (P = rows; l1 only on
    coefficients bounded below by 0, where it equals an L1 penalty); coefficients flagged in
    ``fixed`` keep their value in ``c0``.

    Reduced to a K x K problem through the Cholesky factor of the normal equations
    (|U c - U^-T A^T b|^2 equals the objective up to a constant), then BVLS.
    """
    K = A.shape[1]
    c = np.zeros(K) if c0 is None else np.asarray(c0, np.float64).copy()
    free = np.ones(K, bool) if fixed is None else ~np.asarray(fixed, bool)
    if not free.any():
        return c
    b = b - A[:, ~free] @ c[~free]
    A = A[:, free]
    H = (A.T @ A) / len(b) + np.diag(reg[free])
    g = (A.T @ b) / len(b)
    if l1 is not None:
        g = g - 0.5 * l1[free]
    U = np.linalg.cholesky(H).T
    y = np.linalg.solve(U.T, g)
    lo, hi = lo[free], hi[free]
    if np.isinf(lo).all() and np.isinf(hi).all():
        c[free] = np.linalg.solve(U, y)
    else:
        c[free] = lsq_linear(U, y, bounds=(lo, hi), method="bvls").x
    return c


def _correspond(x, nx, tree, cloud: PointCloud, thr: float, cos_min: float):
    d, j = tree.query(x, distance_upper_bound=thr)
    ok = np.isfinite(d)
    jj = np.where(ok, j, 0)
    ok &= np.einsum("pi,pi->p", nx, cloud.normals[jj]) > cos_min
    return ok, jj


def visible_counts(positions: np.ndarray, faces: np.ndarray, cameras, vertices: np.ndarray,
                   tol: float = 0.002) -> np.ndarray:
    """Number of ``cameras`` that see each of ``vertices`` (int (|vertices|,)).

    A vertex is seen by a camera when it projects inside the image, faces it, and its depth is
    within ``tol`` of the z-buffer of the mesh (``positions`` float (N, 3), ``faces`` (F, 3)).
    """
    from ...performer.raster import rasterize

    P = np.asarray(positions, np.float64)
    nrm = vertex_normals(P, faces).astype(np.float64)
    count = np.zeros(len(vertices), int)
    for cam in cameras:
        xc = P @ cam.R.T + cam.t
        uvw = xc @ cam.K.T
        z = np.maximum(uvw[:, 2], 1e-9)
        xy = uvw[:, :2] / z[:, None]
        H, W = cam.height, cam.width
        r = rasterize(xy[faces], H, W, depth=-xc[faces][..., 2])
        zb = r.interpolate(xc[faces][..., 2:3])[..., 0]
        zb = np.where(r.mask, zb, np.inf)
        v = vertices
        c = np.round(xy[v, 0]).astype(int)
        rr = np.round(xy[v, 1]).astype(int)
        inside = (c >= 0) & (c < W) & (rr >= 0) & (rr < H) & (xc[v, 2] > 0)
        # the 3x3 neighbourhood minimum guards against sub-pixel triangles
        zmin = np.full(len(v), np.inf)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                cc, r2 = np.clip(c + dx, 0, W - 1), np.clip(rr + dy, 0, H - 1)
                zmin = np.minimum(zmin, zb[r2, cc])
        facing = np.einsum("pi,pi->p", nrm[v], cam.center[None, :] - P[v]) > 0
        count += inside & facing & (xc[v, 2] <= zmin + tol)
    return count


def fit_frame(cloud: PointCloud, model, cfg: FitConfig = FitConfig(), *, identity: np.ndarray | None = None,
              fit_identity: bool = True, fit_expression: bool = True, init_pose=None, init_weights: np.ndarray | None = None,
              vertices: np.ndarray | None = None, cameras=None) -> FitResult:
    """Fit the model to one frame's cloud.

    Args:
        cloud: the fused MVS cloud (world frame, with normals).
        model: a :class:`~diffcap.performer.facemodel.FaceModel`.
        identity: float32 (M,) start (or fixed) identity; None = zeros.
        fit_identity: solve for identity too (the neutral frame); False keeps ``identity``.
        fit_expression: solve for expression weights; False keeps ``init_weights`` (the neutral
            frame: zero weights by definition, which removes the identity/expression ambiguity).
        init_pose: (R, t) start pose; None = identity rotation, zero translation.
        init_weights: float32 (E,) start expression weights; None = zeros.
        vertices: fitting vertex ids (default :func:`fitting_vertices`).
        cameras: the cameras of the cloud (for the visibility test; None = no test).
    """
    if len(cloud) < 100:
        raise InputError(f"template fit: the point cloud has only {len(cloud)} points")
    S = fitting_vertices(model) if vertices is None else np.asarray(vertices)
    M, E = model.n_identity, model.n_expressions
    a = np.zeros(M) if identity is None else np.asarray(identity, np.float64).copy()
    w = np.zeros(E) if init_weights is None else np.asarray(init_weights, np.float64).copy()
    R, t = (np.eye(3), np.zeros(3)) if init_pose is None else (np.asarray(init_pose[0], np.float64),
                                                              np.asarray(init_pose[1], np.float64).reshape(3))
    if cfg.visibility and cameras is not None:
        start = model.mesh(a.astype(np.float32), w.astype(np.float32), (R, t))
        seen = visible_counts(start.positions, start.faces, cameras, S, cfg.visibility_tol)
        S = S[seen >= cfg.min_visible_views]
    n0 = model.neutral[S].astype(np.float64)
    B = np.concatenate([model.identity_basis[:, S], model.expression_basis[:, S]], axis=0).astype(np.float64)
    B = np.transpose(B, (1, 2, 0))  # (|S|, 3, M + E)
    tree = cKDTree(cloud.points)
    # vertex normals need the whole mesh around S: use the faces touching S
    fmask = np.isin(model.faces, S).any(axis=1)
    faces_s = model.faces[fmask]
    lo = np.concatenate([np.full(M, -np.inf), np.zeros(E)])
    hi = np.concatenate([np.full(M, np.inf), np.ones(E)])
    fixed = np.zeros(M + E, bool)
    fixed[:M] = not fit_identity
    fixed[M:] = not fit_expression
    reg = np.concatenate([np.full(M, cfg.reg_identity), np.full(E, cfg.reg_expression)])
    rms, matched = np.inf, 0
    for it in range(cfg.iterations):
        frac = it / max(cfg.iterations - 1, 1)
        thr = cfg.max_dist * (cfg.min_dist / cfg.max_dist) ** frac
        l1_now = cfg.l1_start * (cfg.l1_expression / cfg.l1_start) ** frac if cfg.l1_start > 0 else cfg.l1_expression
        l1 = np.concatenate([np.zeros(M), np.full(E, l1_now)])
        c = np.concatenate([a, w])
        p = n0 + B @ c
        full = model.neutral.astype(np.float64).copy()
        full[S] = p
        nrm = vertex_normals(full, faces_s)[S].astype(np.float64)
        x = p @ R.T + t
        ok, j = _correspond(x, nrm @ R.T, tree, cloud, thr, cfg.normal_dot)
        if ok.sum() < 50:
            raise InputError(f"template fit: only {int(ok.sum())} vertices matched the cloud within "
                             f"{thr * 1000:.1f} mm (is the head near the dome centre?)")
        q, nq = cloud.points[j[ok]], cloud.normals[j[ok]]
        dR, dt = _rigid_step(x[ok], q, nq, np.ones(int(ok.sum())))
        R, t = dR @ R, dR @ t + dt
        # coefficient step: n^T R B_v c = n^T (q - t - R n0_v)
        A = np.einsum("pj,pjk->pk", nq @ R, B[ok])
        b = np.einsum("pi,pi->p", nq, q - t - n0[ok] @ R.T)
        c = _bounded_lsq(A, b, reg, lo, hi, l1, fixed, np.concatenate([a, w]))
        a, w = c[:M], c[M:]
        res = A @ c - b
        rms, matched = float(np.sqrt(np.mean(res ** 2))), int(ok.sum())
    pos = (model.neutral.astype(np.float64) + np.tensordot(a, model.identity_basis, axes=1)
           + np.tensordot(w, model.expression_basis, axes=1)) @ R.T + t
    if cfg.refine:
        pos = refine(pos, model.faces, S, cloud, cfg)
    return FitResult(pos.astype(np.float32), R, t, a.astype(np.float32), w.astype(np.float32), rms, matched)


def refine(positions: np.ndarray, faces: np.ndarray, S: np.ndarray, cloud: PointCloud,
           cfg: FitConfig = FitConfig()) -> np.ndarray:
    """Move vertices ``S`` along their normals to follow the cloud, Laplacian-smoothed.

    Solves min_d  sum_matched (d_v - r_v)^2 + smooth * |L d|^2 over the vertices S, where r_v is the
    point-to-plane residual of vertex v along its normal and L the uniform graph Laplacian of the
    mesh restricted to S. Returns float64 (N, 3).
    """
    P = positions.astype(np.float64)
    nrm = vertex_normals(P, faces).astype(np.float64)
    tree = cKDTree(cloud.points)
    x, nx = P[S], nrm[S]
    ok, j = _correspond(x, nx, tree, cloud, cfg.min_dist, cfg.normal_dot)
    q, nq = cloud.points[j], cloud.normals[j]
    denom = np.maximum(np.einsum("pi,pi->p", nq, nx), 0.3)
    r = np.where(ok, np.einsum("pi,pi->p", nq, q - x) / denom, 0.0)
    loc = -np.ones(len(P), np.int64)
    loc[S] = np.arange(len(S))
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = e[(loc[e[:, 0]] >= 0) & (loc[e[:, 1]] >= 0)]
    i0, i1 = loc[e[:, 0]], loc[e[:, 1]]
    n = len(S)
    Adj = sp.coo_matrix((np.ones(len(e)), (i0, i1)), shape=(n, n)).tocsr()
    Adj = ((Adj + Adj.T) > 0).astype(np.float64)
    deg = np.asarray(Adj.sum(axis=1)).ravel()
    L = sp.diags(np.ones(n)) - sp.diags(1.0 / np.maximum(deg, 1)) @ Adj
    W = sp.diags(ok.astype(np.float64))
    A = (W + cfg.refine_smooth * (L.T @ L)).tocsc()
    d = spsolve(A + 1e-8 * sp.identity(n, format="csc"), W @ r)
    d = np.clip(d, -cfg.refine_max, cfg.refine_max)
    out = P.copy()
    out[S] += d[:, None] * nx
    return out


def fitted_mesh(template: Mesh, result: FitResult) -> Mesh:
    """The template mesh (topology, UVs, parts) with the fitted positions."""
    if template.n_vertices != result.positions.shape[0]:
        raise InputError(f"fitted positions have {result.positions.shape[0]} vertices, template {template.n_vertices}")
    return template.with_positions(result.positions)
