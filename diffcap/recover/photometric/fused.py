"""The photometric recovery as compiled Dr.Jit kernels (LLVM backend): the numpy path's math, fused.

Three entry points, each chosen by ``MergeConfig.backend`` ('auto' / 'drjit'): :func:`merge` for
:func:`diffcap.recover.photometric.uvmerge.merge_uv`, :func:`recover_image` for the per-camera
:func:`diffcap.recover.photometric.pipeline.recover_image`, and :func:`zbuffer` / :func:`nearest_triangles`
for the z-buffers of ``uvmerge.depth_view`` and ``photometric.surface_image``. The merge, per frame:

1. one kernel interpolates every covered texel's position, shading normal and dp/du;
2. per view, one kernel projects every texel, tests it against the view's z-buffer and computes
   its weight (:func:`diffcap.recover.photometric.uvmerge.visibility_weights`); the texels with weight > 0
   are compacted (``dr.compress``);
3. per view, one kernel over those texels samples the 7 cross and 7 parallel pattern images
   bilinearly and runs the whole of :func:`diffcap.recover.photometric.samples.recover_samples` (separation,
   per-channel diffuse normals with the near-field iterations, group ratio, specular normals,
   exit Fresnel through the analyzer, albedo, confidence, specular intensity), then adds the
   weighted estimates to the frame's (M, 22) accumulator;
4. one kernel per map width normalizes the accumulator, bakes tangent-space normals and writes
   the S x S maps (one lane per output float: plain stores, no zero fill, no scatter).

Nothing but the inputs, the accumulator and the maps is stored: the per-sample temporaries live
in registers, so the time is the gathers and the arithmetic, on all CPU threads. The numpy path
(``backend = "numpy"``) stays as the reference; ``tests/test_recover_fused.py`` compares the two.

Differences from the numpy path (all below the recovery's own error): bilinear weights are exact
(OpenCV 4's cv2.remap quantizes them to 1/32 pixel; OpenCV 5.1's interpolates at the full float
position), and z-buffer pixels are picked with ``dr.round``.
The pattern images are read in place (numpy -> Dr.Jit is zero-copy for contiguous float32).
"""
from __future__ import annotations

import math
import os

import numpy as np

from ...core.structures import Mesh
from . import albedo as alb
from . import tangent as tan
from .samples import PATTERNS, Context
from .texels import UVMaps, depth_view, dilate_rings

_MAX_INDEX = (1 << 32) - 1


def available() -> bool:
    """True when Dr.Jit's LLVM backend can run here: a libLLVM >= 16 is found (LLVM 14/15 abort
    the process in the first kernel, so they count as absent) and Dr.Jit loads it."""
    from ...core import mitsuba_env

    try:
        info = mitsuba_env.check_llvm()
    except mitsuba_env.EnvironmentProblem:
        return False
    os.environ.setdefault("DRJIT_LIBLLVM_PATH", os.path.realpath(info.path))  # before Dr.Jit's first LLVM use
    try:
        import drjit as dr

        return bool(dr.has_backend(dr.JitBackend.LLVM))
    except Exception:  # noqa: BLE001 - no drjit / LLVM failed to load: the numpy path
        return False


def unimplemented(cfg) -> list[str]:
    """The settings of a :class:`~diffcap.recover.photometric.samples.RecoveryConfig` these kernels do not
    implement, as ``recovery.key = value`` strings (empty: they run it). They implement the ``uniform``
    specular model without shadow rays and without ``pattern_fit``; the rest runs in numpy only."""
    out = []
    if cfg.specular_model != "uniform":
        out.append(f"recovery.specular_model = {cfg.specular_model!r} (the dome's LED-by-LED specular model)")
    if cfg.shadowing:
        out.append("recovery.shadowing = true (shadow rays)")
    if cfg.pattern_fit:
        out.append("recovery.pattern_fit = true")
    return out


def implements(cfg) -> bool:
    """Whether these kernels implement a :class:`~diffcap.recover.photometric.samples.RecoveryConfig`
    (:func:`unimplemented` is empty)."""
    return not unimplemented(cfg)


def require() -> None:
    """Raise :class:`~diffcap.core.errors.EnvironmentProblem` (with the fix) unless :func:`available`."""
    from ...core import mitsuba_env

    mitsuba_env.check_llvm()  # names the fix when no libLLVM >= 16 is found
    if not available():
        raise mitsuba_env.EnvironmentProblem("merge backend 'drjit': Dr.Jit's LLVM backend did not load; "
                                             f"{mitsuba_env.FIX}, or set merge.backend = \"numpy\"")


def _jit():
    """(drjit, its array module): ``drjit.cuda`` where :func:`uses_cuda`, else ``drjit.llvm``."""
    import drjit as dr

    if uses_cuda():
        from drjit import cuda as arrays
    else:
        from drjit import llvm as arrays
    return dr, arrays


def uses_cuda() -> bool:
    """True where the kernels run on the GPU: Mitsuba's variant rule picks CUDA (``DIFFCAP_BACKEND=cuda``,
    or a GPU answers and ``DIFFCAP_BACKEND`` is unset; diffcap.core.mitsuba_env.variant_name) and Dr.Jit
    has its CUDA backend. The arrays then live on the device (inputs are copied there, outputs back)."""
    from ...core import mitsuba_env

    key = os.environ.get("DIFFCAP_BACKEND")
    if key not in _CUDA_CHOICE:
        use = mitsuba_env.variant_name("rgb").startswith("cuda")
        if use:
            import drjit as dr

            use = bool(dr.has_backend(dr.JitBackend.CUDA))
        _CUDA_CHOICE[key] = use
    return _CUDA_CHOICE[key]


_CUDA_CHOICE: dict = {}


ALIGN = 64
"""byte boundary of every host array handed to the kernels"""


def _host(a, dtype) -> np.ndarray:
    """``a`` as a flat C-contiguous ``dtype`` array whose data start on an :data:`ALIGN`-byte
    boundary (copied only where it is not one already). Dr.Jit's LLVM backend maps a host array
    without copying it and compiles unaligned loads where it is not 32-byte aligned, and numpy's
    allocations start on 16-byte boundaries: without this, the same kernel compiles again for each
    pattern of input alignments (docs/SCALE.md)."""
    a = np.ascontiguousarray(a, dtype=dtype).ravel()
    if a.ctypes.data % ALIGN == 0:
        return a
    out = aligned_empty(a.shape, dtype)
    out[...] = a
    return out


def aligned_empty(shape, dtype=np.float32) -> np.ndarray:
    """An uninitialised C-contiguous array starting on an :data:`ALIGN`-byte boundary (e.g. pattern
    stacks the kernels then read without a copy, :func:`_host`)."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape)) * dtype.itemsize
    buf = np.empty(n + ALIGN, np.uint8)
    off = -buf.ctypes.data % ALIGN
    return buf[off:off + n].view(dtype).reshape(shape)


def _f32(a) -> np.ndarray:
    return _host(a, np.float32)


def _stack(a) -> np.ndarray:
    """A pattern stack for the kernels, flat, never copied when it is float32 and contiguous (at 4K
    a camera's two stacks are 1.6 GB: a copy would add that to the peak). Stacks from
    :func:`aligned_empty` (``recover photometric``'s) are aligned; others may compile a kernel
    variant once (:func:`_host`)."""
    return np.ascontiguousarray(a, dtype=np.float32).ravel()


# ---------------------------------------------------------------------------------------------
# small vector helpers on Dr.Jit Array3f


def _nz(dr, v, eps: float = 1e-12):
    """v / max(|v|, eps) (zero vectors stay zero), as :func:`diffcap.recover.photometric.normals.normalize`."""
    return v / dr.maximum(dr.norm(v), eps)


def _smoothstep(dr, x, a: float, b: float):
    t = dr.clip((x - a) * (1.0 / max(b - a, 1e-9)), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _oct_coords(dr, n, grid: int):
    """Octahedral table pixel coordinates (x = column, y = row) of unit vectors n (+z at the centre)."""
    inv = 1.0 / dr.maximum(dr.abs(n.x) + dr.abs(n.y) + dr.abs(n.z), 1e-12)
    ox, oy = n.x * inv, n.y * inv
    back = n.z < 0
    fx = dr.select(ox >= 0, 1.0 - dr.abs(oy), dr.abs(oy) - 1.0)
    fy = dr.select(oy >= 0, 1.0 - dr.abs(ox), dr.abs(ox) - 1.0)
    ox, oy = dr.select(back, fx, ox), dr.select(back, fy, oy)
    return (ox * 0.5 + 0.5) * grid - 0.5, (oy * 0.5 + 0.5) * grid - 0.5


class _Table:
    """A (G, G, C) float32 table for bilinear lookups with replicated borders (cv2 BORDER_REPLICATE).

    Each table cell's channels are stored padded to a power of two (3 -> 4, 7 -> 8, 16 stays), so
    one lookup corner is one packet load of the whole cell (Dr.Jit's packet gather) instead of one
    gather per channel: AVX2 gathers are slow on some CPUs, and the near-field iterations of the
    diffuse normals make these lookups most of the merge kernel's work (docs/SCALE.md)."""

    def __init__(self, llvm, table: np.ndarray):
        self.G = int(table.shape[0])
        self.C = int(table.shape[2])
        self.P = 1 << max(self.C - 1, 0).bit_length()
        padded = np.zeros(table.shape[:2] + (self.P,), np.float32)
        padded[..., :self.C] = table
        self.data = llvm.Float(_f32(padded))

    def lookup(self, dr, llvm, n, channels=None):
        """Bilinear values (list of Float, one per requested channel) at unit vectors n."""
        G = self.G
        xa, xb, ya, yb, fx, fy = _bilinear_taps(dr, llvm, *_oct_coords(dr, n, G), G, G)
        q = [dr.gather(llvm.ArrayXf, self.data, c, shape=(self.P, dr.width(c)))
             for c in (ya * G + xa, ya * G + xb, yb * G + xa, yb * G + xb)]
        return [dr.lerp(dr.lerp(q[0][c], q[1][c], fx), dr.lerp(q[2][c], q[3][c], fx), fy)
                for c in (range(self.C) if channels is None else channels)]


def _bilinear_taps(dr, llvm, x, y, w, h):
    """(x0, x1, y0, y1, fx, fy): the 2 x 2 taps of bilinear filtering at pixel coordinates (x, y) of a
    w x h grid (pixel centres at integers), indices clamped to the grid (replicated border). ``w``,
    ``h``: ints (a fixed grid), or :func:`_size` values (an image's size, opaque)."""
    x0f, y0f = dr.floor(x), dr.floor(y)
    xi, yi = llvm.Int32(x0f), llvm.Int32(y0f)
    w1, h1 = (llvm.Int32(v) - 1 if not isinstance(v, int) else v - 1 for v in (w, h))
    return (llvm.UInt32(dr.clip(xi, 0, w1)), llvm.UInt32(dr.clip(xi + 1, 0, w1)),
            llvm.UInt32(dr.clip(yi, 0, h1)), llvm.UInt32(dr.clip(yi + 1, 0, h1)), x - x0f, y - y0f)


def _size(dr, llvm, n: int):
    """An image dimension as an opaque UInt32: kernels take it as an input, so one compiled kernel
    serves every image size (a cropped camera's window differs per camera and frame; a literal
    size would compile new kernels for each, docs/SCALE.md)."""
    return dr.opaque(llvm.UInt32, int(n))


def _sample_stack(dr, llvm, data, H, W, x, y):
    """The 7 patterns (list of Array3f) of a (7, H, W, 3) stack, bilinear at pixel (x, y) inside the
    image (``H``, ``W``: :func:`_size` values)."""
    xa, xb, ya, yb, fx, fy = _bilinear_taps(dr, llvm, x, y, W, H)
    out = []
    for k in range(7):
        r0, r1 = (ya + k * H) * W, (yb + k * H) * W
        a = dr.lerp(dr.gather(llvm.Array3f, data, r0 + xa), dr.gather(llvm.Array3f, data, r0 + xb), fx)
        b = dr.lerp(dr.gather(llvm.Array3f, data, r1 + xa), dr.gather(llvm.Array3f, data, r1 + xb), fx)
        out.append(dr.lerp(a, b, fy))
    return out


# ---------------------------------------------------------------------------------------------
# cameras


class _Camera:
    """A camera's calibration as opaque Dr.Jit scalars (one compiled kernel serves every camera)."""

    def __init__(self, dr, llvm, cam):
        f = lambda v: dr.opaque(llvm.Float, float(v))  # noqa: E731
        self.R = [[f(cam.R[i, j]) for j in range(3)] for i in range(3)]
        self.t = [f(x) for x in cam.t]
        # the whole image's principal point and the crop's corner (Camera.origin): positions are computed in
        # whole-image pixels and then shifted (exact at and right of / below the corner), as texels.project does
        cx, cy = cam.whole_principal_point()
        self.fx, self.fy, self.cx, self.cy = f(cam.K[0, 0]), f(cam.K[1, 1]), f(cx), f(cy)
        self.ox, self.oy = f(cam.origin[0]), f(cam.origin[1])
        self.center = llvm.Array3f(*[f(x) for x in cam.center])
        self.distorted = bool(np.any(cam.dist != 0))
        self.dist = [f(x) for x in cam.dist]
        self.width, self.height = int(cam.width), int(cam.height)
        self.W, self.H = _size(dr, llvm, cam.width), _size(dr, llvm, cam.height)
        self.xmax, self.ymax = f(cam.width - 1), f(cam.height - 1)
        self.polarized = cam.polarizer_deg is not None
        if self.polarized:
            up = -cam.R[1]  # world direction of image -y (up)
            th = math.radians(cam.polarizer_deg)
            self.up = llvm.Array3f(*[f(x) for x in up])
            self.cos_th, self.sin_th = f(math.cos(th)), f(math.sin(th))

    def project(self, dr, llvm, P):
        """(x, y, z): pixel coordinates and camera depth of world points P (Array3f)."""
        R, t = self.R, self.t
        X = R[0][0] * P.x + R[0][1] * P.y + R[0][2] * P.z + t[0]
        Y = R[1][0] * P.x + R[1][1] * P.y + R[1][2] * P.z + t[1]
        Z = R[2][0] * P.x + R[2][1] * P.y + R[2][2] * P.z + t[2]
        zs = dr.select(dr.abs(Z) < 1e-9, 1e-9, Z)
        a, b = X / zs, Y / zs
        if self.distorted:  # OpenCV's 5-coefficient model (cv2.projectPoints)
            k1, k2, p1, p2, k3 = self.dist
            r2 = a * a + b * b
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            a, b = (a * radial + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a),
                    b * radial + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b)
        return (self.fx * a + self.cx) - self.ox, (self.fy * b + self.cy) - self.oy, Z

    def analyzer(self, dr, llvm, v):
        """World analyzer axes for view directions v (:func:`diffcap.recover.photometric.samples.analyzer_axes`)."""
        d = -v
        xs = _nz(dr, dr.cross(d, self.up))
        ys = dr.cross(-d, xs)
        return xs * self.cos_th + ys * self.sin_th


# ---------------------------------------------------------------------------------------------
# the recovery math (core.recover_samples, per lane)


def _fresnel_sp(dr, cos, eta: float):
    c = dr.clip(cos, 0.0, 1.0)
    ct = dr.sqrt(dr.maximum(1.0 - (1.0 - c * c) * (1.0 / (eta * eta)), 0.0))
    rs = (c - eta * ct) / dr.maximum(c + eta * ct, 1e-12)
    rp = (eta * c - ct) / dr.maximum(eta * c + ct, 1e-12)
    return rs * rs, rp * rp


def _exit_transmission(dr, n, v, ior: float, analyzer):
    Rs, Rp = _fresnel_sp(dr, dr.dot(n, v), ior)
    if analyzer is None:
        return 1.0 - 0.5 * (Rs + Rp)
    so = dr.cross(n, v)
    s2 = dr.dot(so, so)
    sa = dr.dot(so, analyzer)
    q = dr.select(s2 > 1e-12, sa * sa / dr.maximum(s2, 1e-12), 0.5)
    return (1.0 - Rp) + (Rp - Rs) * q


class _Recovery:
    """The dome tables and settings of a :class:`Context`, ready for the kernels."""

    def __init__(self, dr, llvm, ctx: Context):
        cfg = ctx.cfg
        self.cfg = cfg
        self.response = _Table(llvm, ctx.response.table)
        self.inverse = _Table(llvm, ctx.response.inverse)
        self.ratio = None if ctx.ratio is None else _Table(llvm, ctx.ratio)
        self.radius = float(ctx.radius)
        self.L_eq = float(ctx.L_eq)
        self.T_min = float(cfg.min_irradiance * float(ctx.response.table[..., 3].max()))
        tab = alb.directional_albedo_table(float(cfg.alpha_ref), float(cfg.ior))
        self.albedo_tab = llvm.Float(_f32(tab))
        self.n_mu = len(tab)

    def initial(self, dr, llvm, g_dir):
        return _nz(dr, llvm.Array3f(*self.inverse.lookup(dr, llvm, g_dir)))

    def diffuse_normal(self, dr, llvm, g_m, p):
        """(n, T) of one colour channel: :func:`diffcap.recover.photometric.normals.diffuse_normals` for one lane."""
        it = self.cfg.iterations
        target = _nz(dr, g_m)
        n = self.initial(dr, llvm, target) if it > 0 else target
        t = None
        if p is not None and it > 0:
            mag = dr.norm(g_m)
            for _ in range(it):
                t = self.response.lookup(dr, llvm, n)  # whole cells are loaded; unused channels are never interpolated
                Jp = llvm.Array3f(t[4] * p.x + t[5] * p.y + t[6] * p.z,
                                  t[7] * p.x + t[8] * p.y + t[9] * p.z,
                                  t[10] * p.x + t[11] * p.y + t[12] * p.z)
                gp = llvm.Array3f(t[0], t[1], t[2]) + Jp
                k = mag / dr.maximum(dr.norm(gp), 1e-20)
                n = self.initial(dr, llvm, _nz(dr, g_m - k * Jp))
        if t is None:
            t = self.response.lookup(dr, llvm, n, channels=(3, 13, 14, 15))
            T = t[0] if p is None else t[0] + t[1] * p.x + t[2] * p.y + t[3] * p.z
        else:
            T = t[3] + t[13] * p.x + t[14] * p.y + t[15] * p.z
        return n, T

    def recover(self, dr, llvm, cross, par, v, p, analyzer):
        """Per-lane :func:`diffcap.recover.photometric.samples.recover_samples`; cross/par: lists of 7 Array3f."""
        cfg = self.cfg
        sep = cfg.separation
        ks = 1.0 / (sep.t_spec_parallel - sep.t_spec_cross)
        lt = 1.0 / cfg.led_transmission if cfg.led_transmission != 1.0 else 1.0

        def split(c, q, r=None):
            cr = c if r is None else c * r
            S = (q - cr) * ks
            D = (c - sep.t_spec_cross * S) * (1.0 / sep.t_depol) if sep.t_spec_cross else c * (1.0 / sep.t_depol)
            return D * lt, S * lt

        D = [split(cross[k], par[k])[0] for k in range(7)]
        pn = p if cfg.near_field else None
        nd, T = [], []
        for c in range(3):
            g = llvm.Array3f(D[1][c] - D[4][c], D[2][c] - D[5][c], D[3][c] - D[6][c])
            n, t = self.diffuse_normal(dr, llvm, g, pn)
            nd.append(n)
            T.append(t)
        n_diff = nd[1]
        if cfg.normal_source == "diffuse_mean":  # the normal of the channel-mean images; every channel's albedo there
            Dm = [(d.x + d.y + d.z) * (1.0 / 3.0) for d in D]
            n_diff, t = self.diffuse_normal(dr, llvm, llvm.Array3f(Dm[1] - Dm[4], Dm[2] - Dm[5], Dm[3] - Dm[6]), pn)
            T = [t, t, t]
        if self.ratio is not None:
            r = self.ratio.lookup(dr, llvm, n_diff)
            S = [split(cross[k], par[k], r[k])[1] for k in range(7)]
        else:
            S = [split(cross[k], par[k])[1] for k in range(7)]
        Sm = [(s.x + s.y + s.z) * (1.0 / 3.0) for s in S]
        w = _nz(dr, llvm.Array3f(Sm[1] - Sm[4], Sm[2] - Sm[5], Sm[3] - Sm[6]))
        r_dir = _nz(dr, self.radius * w - p) if (cfg.near_field and p is not None) else w
        ns = _nz(dr, r_dir + v)
        if cfg.diffuse_fresnel and cfg.normal_source == "diffuse_mean":
            T = [T[0] * _exit_transmission(dr, n_diff, v, cfg.ior, analyzer)] * 3
        elif cfg.diffuse_fresnel:
            T = [T[c] * _exit_transmission(dr, nd[c], v, cfg.ior, analyzer) for c in range(3)]
        rho = llvm.Array3f(*[dr.select(T[c] > self.T_min, D[0][c] / dr.maximum(T[c], 1e-6), 0.0)
                             for c in range(3)])
        dg = (D[0].x + D[0].y + D[0].z) * (1.0 / 3.0)
        conf = (_smoothstep(dr, w.z, cfg.spec_min_wz, cfg.spec_min_wz + 0.15)
                * _smoothstep(dr, Sm[0] / dr.maximum(dg, 1e-12), cfg.spec_min_ratio, 2 * cfg.spec_min_ratio))
        if cfg.normal_source == "specular":
            nref = ns
        elif cfg.normal_source in ("diffuse", "diffuse_mean"):
            nref = n_diff
        else:
            nref = _nz(dr, conf * ns + (1.0 - conf) * n_diff)
        mu = dr.dot(nref, v)
        # np.interp of the directional-albedo table at clip(mu, 0, 1) (end values held)
        f = dr.clip(mu, 0.0, 1.0) * self.n_mu - 0.5
        i0 = dr.clip(llvm.Int32(dr.floor(f)), 0, self.n_mu - 2)
        fr = dr.clip(f - llvm.Float(i0), 0.0, 1.0)
        A = dr.lerp(dr.gather(llvm.Float, self.albedo_tab, llvm.UInt32(i0)),
                    dr.gather(llvm.Float, self.albedo_tab, llvm.UInt32(i0) + 1), fr)
        rho_s = dr.select(mu > 0.05, dr.maximum(Sm[0], 0.0) / dr.maximum(self.L_eq * A, 1e-12), 0.0)
        return rho, rho_s, nd, ns, nref, conf, D[0], S[0]


# ---------------------------------------------------------------------------------------------
# image space (per camera)


def recover_image(camera, cross: np.ndarray, parallel: np.ndarray, position: np.ndarray, mask: np.ndarray,
                  ctx: Context) -> dict[str, np.ndarray]:
    """:func:`diffcap.recover.photometric.pipeline.recover_image` as Dr.Jit kernels (same arguments and result).

    One kernel recovers the masked pixels (compacted) into per-component arrays; one more per map
    width writes the (H, W[, C]) maps densely, zero outside the mask.
    """
    dr, llvm = _jit()
    Float, UInt32, Array3f = llvm.Float, llvm.UInt32, llvm.Array3f
    H, W = mask.shape
    if cross.shape != (7, H, W, 3) or parallel.shape != cross.shape or position.shape != (H, W, 3):
        raise ValueError(f"{camera.name}: stacks {cross.shape} / {parallel.shape}, position {position.shape}, "
                         f"expected (7, {H}, {W}, 3) and ({H}, {W}, 3)")
    cross = np.ascontiguousarray(cross, np.float32)
    parallel = np.ascontiguousarray(parallel, np.float32)
    flat = np.flatnonzero(np.asarray(mask).ravel())
    out_shapes = {"albedo": 3, "specular": 1, "normal": 3, "normal_specular": 3, "spec_conf": 1, "diffuse_full": 3,
                  "specular_full": 3, "normal_diffuse_r": 3, "normal_diffuse_g": 3, "normal_diffuse_b": 3}
    if len(flat) == 0:
        out = {k: np.zeros((H, W, c) if c > 1 else (H, W), np.float32) for k, c in out_shapes.items()}
        out["mask"] = np.asarray(mask, np.float32)
        return out
    idx = UInt32(_host(flat, np.uint32))
    yy, xx = np.divmod(flat, W)
    c = _Camera(dr, llvm, camera)
    rec = _Recovery(dr, llvm, ctx)
    p = dr.gather(Array3f, Float(_f32(position)), idx)
    # the pixel centre's ray, as Camera.pixel_rays (pinhole), toward the camera: v = -R^T K^-1 (x, y, 1),
    # in whole-image pixels (c.cx, c.cy are the whole image's principal point)
    a = (Float(_f32(xx + camera.origin[0])) - c.cx) / c.fx
    b = (Float(_f32(yy + camera.origin[1])) - c.cy) / c.fy
    R = c.R
    d = Array3f(R[0][0] * a + R[1][0] * b + R[2][0], R[0][1] * a + R[1][1] * b + R[2][1],
                R[0][2] * a + R[1][2] * b + R[2][2])
    v = -_nz(dr, d)
    cf, pf = Float(_stack(cross)), Float(_stack(parallel))
    HW = _size(dr, llvm, H * W)
    cr = [dr.gather(Array3f, cf, idx + k * HW) for k in range(7)]
    pa = [dr.gather(Array3f, pf, idx + k * HW) for k in range(7)]
    ana = c.analyzer(dr, llvm, v) if (rec.cfg.diffuse_fresnel and c.polarized) else None
    rho, rho_s, nd, ns, nref, conf, D0, S0 = rec.recover(dr, llvm, cr, pa, v, p, ana)
    vals = {"albedo": rho, "specular": rho_s, "normal": nref, "normal_specular": ns, "spec_conf": conf,
            "diffuse_full": D0, "specular_full": S0, "normal_diffuse_r": nd[0], "normal_diffuse_g": nd[1],
            "normal_diffuse_b": nd[2]}
    comps = {k: ([x.x, x.y, x.z] if isinstance(x, Array3f) else [Float(x)]) for k, x in vals.items()}
    dr.eval(*[q for lst in comps.values() for q in lst])  # per-pixel results, one array per component
    rows = _rows(llvm, flat, H * W)
    out = {}
    for k, lst in comps.items():
        r, ok, kk = _output_lanes(dr, llvm, rows, len(lst))
        val = dr.gather(Float, lst[0], r, ok)
        for q in range(1, len(lst)):
            val = dr.select(kk == q, dr.gather(Float, lst[q], r, ok), val)
        out[k] = val
    dr.eval(*out.values())
    res = {k: v_.numpy().reshape((H, W, out_shapes[k]) if out_shapes[k] > 1 else (H, W)) for k, v_ in out.items()}
    res["mask"] = np.asarray(mask, np.float32)
    return res


# ---------------------------------------------------------------------------------------------
# z-buffer


def zbuffer(xy: np.ndarray, z: np.ndarray, faces: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest camera depth per pixel centre, float32 (h, w), inf where no triangle covers it.

    ``xy``: float (V, 3) -> pixel coordinates (V, 2) at the z-buffer's size (pixel centres at
    integers); ``z``: camera depth (V,); ``faces``: (F, 3) triangles in front of the camera. The
    same coverage rule as :func:`diffcap.performer.raster.rasterize` (barycentrics >= -1e-7 in
    float64, so shared edges leave no holes; depth interpolated linearly in the image); every
    (triangle, pixel of its bounding box) pair is one lane, and the nearest wins by an atomic min.
    """
    return _depth_and_triangle(xy, z, faces, h, w, triangles=False)[0]


def nearest_triangles(xy: np.ndarray, z: np.ndarray, faces: np.ndarray, h: int, w: int) -> np.ndarray:
    """int64 (h, w): index into ``faces`` of the nearest triangle at each pixel centre, -1 where none.

    As :func:`zbuffer`, then a second pass keeps, per pixel, the lowest triangle index among the
    lanes at the nearest depth (so ties on shared edges resolve the same way on every run).
    """
    return _depth_and_triangle(xy, z, faces, h, w, triangles=True)[1]


def _depth_and_triangle(xy, z, faces, h: int, w: int, triangles: bool):
    from ...performer.raster import _candidates

    dr, llvm = _jit()
    tri_xy = np.asarray(xy, np.float64)[faces]
    x0, y0, bw, n = _candidates(tri_xy, h, w)
    zbuf = dr.full(llvm.Float, float("inf"), h * w)
    tri = np.full((h, w), -1, np.int64)
    total = int(n.sum())
    if total == 0:
        return zbuf.numpy().reshape(h, w).copy(), tri
    if total > _MAX_INDEX:
        raise ValueError(f"z-buffer {w}x{h}: {total} candidate pixels exceed the 32-bit range")
    F64, U32 = llvm.Float64, llvm.UInt32
    # the triangle and pixel of each lane (numpy: integer division in vector lanes can trap on x86)
    t_np = np.repeat(np.arange(len(n), dtype=np.int64), n)
    off = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(n) - n, n)
    px_np = x0[t_np] + off % bw[t_np]
    py_np = y0[t_np] + off // bw[t_np]
    t, px, py = U32(_host(t_np, np.uint32)), U32(_host(px_np, np.uint32)), U32(_host(py_np, np.uint32))
    corners = F64(_host(tri_xy, np.float64))
    zc = llvm.Float(_f32(np.asarray(z, np.float32)[faces]))
    a = [dr.gather(F64, corners, t * 6 + j) for j in range(6)]
    v0x, v0y, v1x, v1y = a[2] - a[0], a[3] - a[1], a[4] - a[0], a[5] - a[1]
    den = v0x * v1y - v1x * v0y
    ok = dr.abs(den) > 1e-14
    den = dr.select(ok, den, 1.0)
    qx, qy = F64(px) - a[0], F64(py) - a[1]
    l1 = (qx * v1y - v1x * qy) / den
    l2 = (v0x * qy - qx * v0y) / den
    l0 = 1.0 - l1 - l2
    inside = ok & (l0 >= -1e-7) & (l1 >= -1e-7) & (l2 >= -1e-7)
    # interpolate with the clipped, renormalized weights, as rasterize's barycentrics
    c0, c1, c2 = dr.clip(l0, 0.0, 1.0), dr.clip(l1, 0.0, 1.0), dr.clip(l2, 0.0, 1.0)
    cs = dr.maximum(c0 + c1 + c2, 1e-12)
    zt = [llvm.Float64(dr.gather(llvm.Float, zc, t * 3 + j)) for j in range(3)]
    depth = llvm.Float((c0 * zt[0] + c1 * zt[1] + c2 * zt[2]) / cs)
    pix = py * _size(dr, llvm, w) + px
    if triangles:
        dr.eval(depth, inside)  # stored, so both passes compare the very same floats
    dr.scatter_reduce(dr.ReduceOp.Min, zbuf, depth, pix, inside)
    dr.eval(zbuf)
    if triangles:
        win = inside & (depth == dr.gather(llvm.Float, zbuf, pix))
        best = dr.full(U32, _NO_ROW, h * w)
        dr.scatter_reduce(dr.ReduceOp.Min, best, t, pix, win)
        b = best.numpy().reshape(h, w)
        tri = np.where(b == _NO_ROW, -1, b.astype(np.int64))
    return zbuf.numpy().reshape(h, w).copy(), tri


# ---------------------------------------------------------------------------------------------
# the merge


def merge(views, mesh: Mesh, layout, ctx: Context, cfg, depth_views=None, progress=None, timings=None):
    """:func:`diffcap.recover.photometric.uvmerge.merge_uv` on Dr.Jit's LLVM backend (same arguments and result).

    ``timings``: optional dict that receives the seconds of each step (for benchmarks).
    """
    if ctx.cfg.specular_model != "uniform":
        raise ValueError(f"the Dr.Jit kernels implement specular_model 'uniform' only, not {ctx.cfg.specular_model!r}")

    clock = _Clock(timings)
    dr, llvm = _jit()
    Float, UInt32, Array3f = llvm.Float, llvm.UInt32, llvm.Array3f
    S = int(layout.size)
    M = len(layout.index)
    if M * 22 > _MAX_INDEX or S * S * 9 > _MAX_INDEX:
        raise ValueError(f"UV map {S}^2 with {M} texels exceeds the 32-bit index range of the fused merge")
    if depth_views is None:
        depth_views = [depth_view(v[0], mesh, cfg, zbuffer=zbuffer) for v in views]
        clock("depth views")
    rec = _Recovery(dr, llvm, ctx)

    # 1. the frame's surface at every covered texel
    pos = Float(_f32(mesh.positions))
    vn = Float(_f32(mesh.vertex_normals()))
    faces = UInt32(_host(mesh.faces, np.uint32))
    dpdu_f = Float(_f32(tan.face_dpdu(mesh.positions, mesh.faces, mesh.uv, mesh.face_uv)))
    lane = dr.arange(UInt32, M)
    face = UInt32(_host(layout.face, np.uint32))
    bary = dr.gather(Array3f, Float(_f32(layout.bary)), lane)
    P, N = Array3f(0.0), Array3f(0.0)
    for k in range(3):
        vk = dr.gather(UInt32, faces, face * 3 + k)
        P += bary[k] * dr.gather(Array3f, pos, vk)
        N += bary[k] * dr.gather(Array3f, vn, vk)
    N = _nz(dr, N)
    dpdu = dr.gather(Array3f, dpdu_f, face)
    dr.eval(P, N, dpdu)
    clock("texel surface")

    acc = dr.zeros(Float, M * 22)
    for (cam, *stacks), dv in zip(views, depth_views):
        cross, par = stacks if len(stacks) == 2 else stacks[0]()
        cross = np.ascontiguousarray(cross, np.float32)
        par = np.ascontiguousarray(par, np.float32)
        clock("view input")
        if cross.shape != (7, cam.height, cam.width, 3) or par.shape != cross.shape:
            raise ValueError(f"{cam.name}: pattern stacks {cross.shape} / {par.shape}, expected "
                             f"(7, {cam.height}, {cam.width}, 3)")
        c = _Camera(dr, llvm, cam)
        # 2. visibility and weight of every texel from this view
        wgt = _weights(dr, llvm, c, dv, P, N, cfg)
        idx = dr.compress(wgt > 0)
        clock("visibility")
        if len(idx) > 0:
            _accumulate(dr, llvm, c, rec, cross, par, idx, wgt, P, acc)
        clock("recovery")
        del cross, par
        dr.flush_malloc_cache()  # this view's stacks and temporaries back to the system before the next view loads
        if progress is not None:
            progress(M)

    # 4. normalize, bake, write the maps (one lane per output float; unseen texels get 0)
    rows = _texel_rows(llvm, layout)

    def texel(C: int):
        return _output_lanes(dr, llvm, rows, C)

    def col(r, ok, c):
        return dr.gather(Float, acc, r * 22 + c, ok)

    def pick(v, k):
        return dr.select(k == 0, v.x, dr.select(k == 1, v.y, v.z))

    def unit(r, ok, c0):
        return _nz(dr, Array3f(col(r, ok, c0), col(r, ok, c0 + 1), col(r, ok, c0 + 2)))

    maps = {}
    r, ok, k = texel(1)
    maps["weight"], maps["spec_weight"] = col(r, ok, 0), col(r, ok, 20)
    w = maps["weight"]
    maps["specular"] = dr.select(w > 0, col(r, ok, 4) / dr.maximum(w, 1e-30), 0.0)
    maps["views"] = UInt32(col(r, ok, 21))
    r, ok, k = texel(3)
    w = col(r, ok, 0)
    maps["albedo"] = dr.select(w > 0, col(r, ok, 1 + k) / dr.maximum(w, 1e-30), 0.0)
    n = unit(r, ok, 5)
    maps["normal"] = pick(n, k)
    maps["normal_specular"] = pick(unit(r, ok, 8), k)
    on = ok & (w > 0)
    ns_, dp_ = dr.gather(Array3f, N, r, on), dr.gather(Array3f, dpdu, r, on)
    s_ = _nz(dr, dp_ - ns_ * dr.dot(ns_, dp_))
    loc = _nz(dr, Array3f(dr.dot(n, s_), dr.dot(n, dr.cross(ns_, s_)), dr.maximum(dr.dot(n, ns_), 1e-3)))
    maps["normal_tangent"] = dr.select(on, pick(loc, k), 0.0)
    r, ok, k = texel(9)
    g = k // 3
    maps["normal_diffuse"] = pick(unit(r, ok, 11 + 3 * g), k - 3 * g)
    dr.eval(*maps.values())
    clock("maps")
    shapes = {"albedo": (S, S, 3), "normal": (S, S, 3), "normal_tangent": (S, S, 3),
              "normal_specular": (S, S, 3), "normal_diffuse": (S, S, 3, 3)}
    out = {k: v.numpy().reshape(shapes.get(k, (S, S))) for k, v in maps.items()}
    if cfg.dilate_px > 0:
        grow = {k: out[k] for k in ("albedo", "specular", "normal", "normal_tangent", "normal_specular",
                                    "normal_diffuse")}
        dilate_rings(grow, out["weight"] > 0, cfg.dilate_px, renormalize=("normal", "normal_tangent", "normal_specular"))
    clock("dilation")
    return UVMaps(**out)


_NO_ROW = 0xFFFFFFFF
_ROWS: dict = {}


def _rows(llvm, flat: np.ndarray, n: int):
    """UInt32 (n,): the position of each of n pixels in the compacted list ``flat`` (``_NO_ROW`` if absent)."""
    rows = np.full(n, _NO_ROW, np.uint32)
    rows[flat] = np.arange(len(flat), dtype=np.uint32)
    return llvm.UInt32(_host(rows, np.uint32))


def _texel_rows(llvm, layout):
    """:func:`_rows` of a layout's covered texels in its S x S map, built once per layout."""
    hit = _ROWS.get(id(layout))
    if hit is None or hit[0] is not layout:
        _ROWS.clear()
        hit = _ROWS[id(layout)] = (layout, _rows(llvm, layout.index, layout.size * layout.size))
    return hit[1]


def _output_lanes(dr, llvm, rows, C: int):
    """(row, covered, component) for one lane per output float of an (n, C) map: lane L is component
    L % C of pixel L // C, so a map is written once, densely (no zero fill, no scatter: both are slow
    here), with uncovered pixels left to 0 by masked gathers. ``rows``: :func:`_rows`."""
    L = dr.arange(llvm.UInt32, dr.width(rows) * C)
    j = L // C  # division by a constant: a multiply and shift
    r = dr.gather(llvm.UInt32, rows, j)
    return r, r != _NO_ROW, L - j * C


class _Clock:
    """Adds the seconds since the previous call to ``timings[name]`` (no-op without a dict)."""

    def __init__(self, timings):
        import time

        self.timings, self.now = timings, time.perf_counter
        self.t = self.now()

    def __call__(self, name: str):
        if self.timings is None:
            return
        if name in ("visibility", "recovery", "maps", "texel surface"):
            import drjit as dr

            dr.sync_thread()  # kernels run asynchronously: charge them to their step
        t = self.now()
        self.timings[name] = self.timings.get(name, 0.0) + t - self.t
        self.t = t


def _weights(dr, llvm, c: _Camera, dv, P, N, cfg):
    """Per-texel weight of one view (0 where not visible): :func:`diffcap.recover.photometric.uvmerge.visibility_weights`."""
    h, w = dv.z.shape
    zbuf = llvm.Float(_f32(dv.z))
    edge = llvm.Float(_f32(dv.edge_dist))
    x, y, z = c.project(dr, llvm, P)
    v = _nz(dr, c.center - P)
    cos = dr.dot(N, v)
    s = float(dv.scale)
    wo, ho = _size(dr, llvm, w), _size(dr, llvm, h)
    xs = llvm.UInt32(dr.clip(llvm.Int32(dr.round((x + 0.5) * s - 0.5)), 0, llvm.Int32(wo) - 1))
    ys = llvm.UInt32(dr.clip(llvm.Int32(dr.round((y + 0.5) * s - 0.5)), 0, llvm.Int32(ho) - 1))
    inside = (x >= 0) & (x <= c.xmax) & (y >= 0) & (y <= c.ymax)
    tol = cfg.depth_tol_px * (z / (c.fx * s)) / dr.maximum(cos, 0.2)
    pix = ys * wo + xs
    zb = dr.gather(llvm.Float, zbuf, pix)
    vis = inside & (z > 0) & (z <= zb + tol) & (cos > cfg.min_cos)
    t = dr.clip(dr.gather(llvm.Float, edge, pix) * (1.0 / max(cfg.edge_px, 1e-6)), 0.0, 1.0)
    cp = dr.maximum(cos, 0.0)
    vw = cp * cp if cfg.view_power == 2.0 else dr.power(cp, float(cfg.view_power))
    wgt = dr.select(vis, vw * t * t * (3.0 - 2.0 * t), 0.0)
    dr.eval(wgt)
    return wgt


def _accumulate(dr, llvm, c: _Camera, rec: _Recovery, cross, par, idx, wgt, P, acc):
    """Recover the visible texels ``idx`` from one view and add their weighted estimates to ``acc``."""
    H, W = c.H, c.W
    p = dr.gather(llvm.Array3f, P, idx)
    w = dr.gather(llvm.Float, wgt, idx)
    x, y, _ = c.project(dr, llvm, p)
    v = _nz(dr, c.center - p)
    cr = _sample_stack(dr, llvm, llvm.Float(_stack(cross)), H, W, x, y)
    pa = _sample_stack(dr, llvm, llvm.Float(_stack(par)), H, W, x, y)
    ana = c.analyzer(dr, llvm, v) if (rec.cfg.diffuse_fresnel and c.polarized) else None
    rho, rho_s, nd, ns, nref, conf, _, _ = rec.recover(dr, llvm, cr, pa, v, p, ana)
    wc = w * conf
    cols = [w, *(w * rho), w * rho_s, *(w * nref), *(wc * ns)]
    for n in nd:
        cols += [*(w * n)]
    cols += [wc, llvm.Float(1.0)]
    base = idx * 22
    for k, val in enumerate(cols):
        dr.scatter_add(acc, val, base + k, mode=dr.ReduceMode.NoConflicts)  # a view adds to each texel once
    dr.eval(acc)
