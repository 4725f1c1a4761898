"""The FAST renderer: one camera pass per view and time that evaluates every LED at each hit.

Per pixel sample (box filter, ``spp`` jittered samples per pixel, OpenCV pixel grid) one
primary ray finds the surface; a Dr.Jit loop over all lit LEDs then casts one shadow ray per
LED and accumulates, for *every* requested lighting pattern at once, the diffuse and the
specular radiance that reaches the camera through its analyzer. Runs in any RGB variant
(``llvm_ad_rgb`` on CPU, ``cuda_ad_rgb`` on a GPU): polarization is handled analytically,
with the same model as Mitsuba's ``pplastic`` in a polarized variant (diffcap.capture.reference):

- LED l: a small Lambertian disk (intensity I cos(beta), one-sided, toward the dome centre;
  ``led_model="point"``: an isotropic point of intensity I, for validation scenes) behind an
  ideal linear polarizer (transmits half, fully polarized along ``led_pol_axis`` projected
  perpendicular to the ray).
- Specular: GGX microfacet lobe, D G / (4 cos_o), scaled by rho_s; the LED's field is split
  into s/p components of the microfacet's plane of incidence, reflected with the Fresnel
  amplitudes r_s, r_p of the coat (IOR ``ior``), and projected on the analyzer.
- Diffuse: Fresnel transmission in (T_s, T_p of the polarized LED light w.r.t. the shading
  normal), Lambert rho_d / pi, depolarized, Fresnel transmission out, whose s/p imbalance
  the analyzer sees: 0.5 (T_s (a.s)^2 + T_p (a.p)^2).
- Analyzer: the Stokes frame of Mitsuba's ``stokes`` integrator (x = d x sensor-up,
  y = (-d) x x), axis a = cos(theta) x + sin(theta) y (docs/NOTATION.md); cameras without a
  polarizer record S0.
- Normal maps: Mitsuba's (3.7.1+) ``normalmap``: frame from dp/du (Gram-Schmidt), its check
  that the light is on the same side of the interpolated and the perturbed normal, its
  ``flip_invalid_normals`` and its terminator shadowing term 2 / (1 + sqrt(1 + a^2 tan^2 theta_l)),
  a^2 = min(tan^2(tilt) / 8, 1) (Conty Estevez et al. 2019), both on by default in Mitsuba.

Fresnel amplitudes come from Mitsuba's ``fresnel_polarized``, the GGX D and Smith G from its
``MicrofacetDistribution`` (in the shading frame); tests/test_core_optics.py checks them against the
numpy reference, diffcap.core.optics, that recovery uses.

The kernel reads in steps (:meth:`FastRenderer._chunk` is the driver): primary hits, materials,
shading frame, analyzer, the LED term inside a Dr.Jit loop over the lit LEDs, outputs.

Two paths for the LED term (``led_sampling``, the capture config's switch of the same name):
``"all"`` sums every lit LED at every pixel sample (the original path); ``"unit"`` sums, per sample,
one LED of each cluster of lit LEDs sharing a unit and a polarization group (weighted by the
cluster's size, stratified over the pixel's samples), jitters the pixel samples in strata, and
shades only the samples that hit a surface (docs/CAPTURE_SPEED.md; benchmarks/bench_capture.py).

Direct light only (one bounce, no inter-reflection, no subsurface transport). Output images
are linear radiance, W/(sr m^2), per RGB channel, for white LEDs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from ..stage.schedule import Subframe, led_intensities, subframes as schedule_subframes
from .content import ContentSource, SceneContent, content_at, shape_entries, update_positions
from . import visibility as _vis
from .sampling import clusters as _clusters, expander as _expander, strata as _strata

LedModel = Literal["disk", "point"]
LedSampling = Literal["all", "unit", "interleaved"]
_CLUSTERED = ("unit", "interleaved")

GT_NAMES = ("alpha", "albedo", "specular", "roughness", "normal", "geo_normal", "position", "uv", "depth", "part")
"""Ground-truth buffers of :func:`render_gt` (see its docstring for dtype, shape and units)."""


def _mi():
    import mitsuba as mi

    v = mi.variant()
    if v is None or "polarized" in v or not v.endswith("_rgb"):
        raise RuntimeError(f"the fast renderer needs an RGB variant (diffcap.core.mitsuba_env.init('rgb')), not {v}")
    return mi


def spec_key(spec) -> tuple[str, str]:
    """(pattern, group) of a SubframeSpec: lighting conditions are identified by it."""
    return (spec.pattern, spec.group)


@dataclass
class _MatTex:
    ptr: object
    albedo: object
    specular: object
    roughness: object
    normal: object | None
    eta: float


def _tex(mi, value):
    v = np.asarray(value)
    if v.ndim == 0:
        return float(v)
    if v.shape == (3,):
        return mi.Color3f(*[float(x) for x in v])
    from .materials import texture_dict

    return mi.load_dict(texture_dict(v))


def _eval(mi, tex, si, active, channels):
    if isinstance(tex, float):
        return mi.Float(tex) if channels == 1 else mi.Color3f(tex)
    if isinstance(tex, mi.Color3f):
        return mi.Color3f(tex)
    if channels == 1:
        return tex.eval_1(si, active)
    return mi.Color3f(tex.eval(si, active))


def _fresnel(mi, dr, cos_i, eta):
    """Fresnel amplitudes (r_s, r_p) for light in air hitting a dielectric of relative IOR eta (Mitsuba's)."""
    a_s, a_p = mi.fresnel_polarized(dr.clip(cos_i, 0.0, 1.0), eta)[:2]
    return dr.real(a_s), dr.real(a_p)


@dataclass
class _Primary:
    """The camera rays of one chunk (n = pixels x spp lanes, or the hit lanes alone when compacted)."""

    n: int
    pix: object    # UInt32 global pixel index of each lane
    s: object      # UInt32 the lane's sample number within its pixel (0 .. spp-1)
    d: object      # Vector3f: unit ray directions, world
    C: object      # Point3f: the camera centre
    ax: list       # the camera's axes (rows of R) as Vector3f: image x, image y (down), optical axis
    si: object     # SurfaceInteraction3f of the first hit
    valid: object  # Bool: the ray hit a surface


@dataclass
class _Hit:
    """Material values at the hits."""

    alb: object       # Color3f rho_d
    rho_s: object     # Float specular intensity
    alpha: object     # Float GGX roughness (>= 1e-4)
    eta: object       # Float relative IOR of the coat
    nmap: object      # Color3f tangent-space normal map value in [0, 1] ((0.5, 0.5, 1) without a map)
    has_nmap: object  # Bool
    part: object      # UInt32 1 + index of the shape hit (0 = none)


@dataclass
class _Shading:
    """The shading frame of the hits (normal map applied)."""

    n_s: object     # Vector3f interpolated vertex normal
    nrm: object     # Vector3f perturbed shading normal
    v: object       # Vector3f unit direction to the camera
    cos_v: object   # Float nrm . v
    front: object   # Bool: hit and seen from the front
    sh_a2: object   # Float alpha^2 of the normal map's shadowing term (0 without a map)
    frame: object   # Frame3f around nrm
    v_loc: object   # Vector3f v in that frame
    ggx: object     # MicrofacetDistribution (GGX, the hits' alpha)


@dataclass
class _Analyzer:
    """The camera's analyzer at the hits."""

    a_hat: object   # Vector3f world transmission axis, or None (no polarizer: S0)
    d_out: object   # Float Fresnel exit factor of the depolarized diffuse light through the analyzer


class FastRenderer:
    """Renders one camera of the dome with the fast analytic renderer.

    Args:
        dome: :class:`~diffcap.stage.dome.Dome`.
        camera: :class:`~diffcap.stage.cameras.Camera` (render small with ``camera.scaled(s)``);
            the attribute ``camera`` may be reassigned between renders (same scene, another view).
        content: the first :class:`SceneContent` (replace with :meth:`set_content`).
        spp: pixel samples (box filter).
        seed: pixel-jitter seed; the same seed gives bitwise-identical images.
        chunk_samples: samples per kernel launch (memory bound; default 2^20 on CPU, 2^23 on CUDA).
        led_model: ``"disk"`` (the stage's LEDs: one-sided, cosine emission toward the dome centre)
            or ``"point"`` (isotropic point LEDs, for validation scenes that isolate the LED model).
        pixel_centres: one ray through each pixel centre instead of jittered samples (every
            sample of a pixel is then the same ray; use ``spp=1``): images and ground-truth
            buffers see exactly the same surface point.
        led_sampling: ``"all"`` evaluates every lit LED at every sample (exact LED sum, the
            original path); ``"unit"`` evaluates, per sample, one LED of each cluster of lit LEDs
            that share a unit and a polarization group, weighted by the cluster's size and
            stratified over the pixel's samples (sample s of a pixel takes member
            (s + o + j) mod size of cluster j, o a per-pixel hash): unbiased, and the LEDs of a
            cluster (a few cm apart on a ring, 1.6 m away) differ little, so it adds little noise
            for 1/size of the shading and shadow rays (benchmarks/bench_capture.py measures both).
            ``"interleaved"``: as ``"unit"``, and the samples of a pixel fall in ``split`` classes
            (sample s in class (s + o2) mod split, o2 a per-pixel hash) that share the clusters,
            each class taking every split-th one, weighted by split: 1/split of the LED loop and
            its shadow rays per sample, unbiased (each cluster is still evaluated in every pixel).
        compact: run the shading and the LED loop on the samples that hit a surface only
            (default: with ``led_sampling="unit"`` or ``"interleaved"``); the same numbers per
            sample, the background lanes cost nothing.
        split: the number of sample classes of ``"interleaved"`` (default 2; it must divide spp).
    """

    def __init__(self, dome, camera, content: SceneContent, *, spp: int = 4, seed: int = 0,
                 chunk_samples: int | None = None, led_model: LedModel = "disk", pixel_centres: bool = False,
                 led_sampling: LedSampling = "all", compact: bool | None = None, stratified: bool | None = None,
                 split: int | None = None):
        mi = _mi()
        self.dome, self.camera, self.spp, self.seed = dome, camera, int(spp), int(seed)
        if self.spp < 1:
            raise ValueError("spp must be >= 1")
        if led_model not in ("disk", "point"):
            raise ValueError(f"led_model must be 'disk' or 'point', got {led_model!r}")
        if led_sampling not in ("all",) + _CLUSTERED:
            raise ValueError(f"led_sampling must be 'all', 'unit' or 'interleaved', got {led_sampling!r}")
        self.led_model, self.pixel_centres = led_model, bool(pixel_centres)
        self.led_sampling = led_sampling
        clustered = led_sampling in _CLUSTERED
        self.split = int(split if split is not None else 2)
        if led_sampling == "interleaved" and (self.split < 1 or self.spp % self.split):
            raise ValueError(f"led_split must divide spp (spp {self.spp}, led_split {self.split})")
        self.stratified = clustered if stratified is None else bool(stratified)
        self.compact = clustered if compact is None else bool(compact)
        self.chunk = int(chunk_samples or (1 << 23 if mi.variant().startswith("cuda") else 1 << 20))
        self._content = None
        self.visibility = None  # a visibility.VertexVisibility (see cache_visibility), or None: shadow rays
        self.set_content(content)

    def set_content(self, content: SceneContent) -> None:
        """Use new shapes; same topology updates vertex buffers in place (no scene rebuild)."""
        mi = _mi()
        if self._content is not None and self._content.same_topology(content):
            update_positions(self._params, content)
            self._content = content
            return
        self.visibility = None  # a new topology: a cached visibility's vertex indices no longer apply
        scene = mi.load_dict({"type": "scene", **shape_entries(content, with_bsdf=False)}, optimize=False)
        by_id = {s.id(): s for s in scene.shapes()}
        mats = []
        for spec in content.shapes:
            m = spec.material
            mats.append(_MatTex(mi.ShapePtr(by_id[spec.name]), _tex(mi, m.albedo), _tex(mi, m.specular),
                                _tex(mi, m.roughness),
                                None if m.normal is None else _tex(mi, np.clip((m.normal + 1) * 0.5, 0, 1)),
                                float(m.ior)))
        self._scene, self._mats, self._content = scene, mats, content
        self._params = mi.traverse(scene)

    def cache_visibility(self) -> None:
        """Cache the LED clusters' visibility from every vertex of the current content (diffcap.capture.visibility);
        later passes, at any time, read it instead of casting shadow rays. ``self.visibility = None`` undoes it."""
        mi = _mi()
        import drjit as dr

        self.visibility = _vis.build(mi, dr, self._scene, self._content, self.dome)

    # ------------------------------------------------------------------ the pass
    def render(self, specs: Sequence, *, gt: bool = False, analyzer_deg: float | None | str = "camera") -> dict:
        """One pass: every lighting condition in ``specs`` from the current content.

        Args:
            specs: SubframeSpec-like objects (``.pattern``, ``.group``); duplicates are rendered once.
            gt: also return the ground-truth buffers (see :func:`render_gt`).
            analyzer_deg: analyzer angle in the image plane (docs/NOTATION.md); ``"camera"`` uses
                ``camera.polarizer_deg``; None records S0 (no polarizer).

        Returns:
            ``{"diffuse": {key: (H, W, 3)}, "specular": {key: (H, W, 3)}, "gt": {...}}`` with
            key = (pattern, group), float32 linear radiance; image = diffuse + specular.
        """
        mi = _mi()
        import drjit as dr

        cam = self.camera
        theta = cam.polarizer_deg if analyzer_deg == "camera" else analyzer_deg
        keys = list(dict.fromkeys(spec_key(s) for s in specs))
        specs_u = {spec_key(s): s for s in specs}
        Wl = np.stack([led_intensities(self.dome, specs_u[k]) for k in keys]) if keys else np.zeros((0, self.dome.n_leds))
        lit = np.nonzero(Wl.max(axis=0) > 0)[0] if keys else np.zeros(0, np.int64)
        H, W, spp = cam.height, cam.width, self.spp
        n_pix = H * W
        per = max(1, self.chunk // spp)
        diff = np.zeros((len(keys), n_pix, 3), np.float32)
        spec = np.zeros((len(keys), n_pix, 3), np.float32)
        gts = {} if not gt else {n: None for n in GT_NAMES}
        gt_parts = []
        led = self._led_arrays(mi, lit, Wl)
        if self.visibility is not None:
            P = _vis.mesh_arrays(self._content)[0].astype(np.float32)
            led["vpos"] = mi.Point3f(np.ascontiguousarray(P[:, 0]), np.ascontiguousarray(P[:, 1]),
                                     np.ascontiguousarray(P[:, 2]))
        for p0 in range(0, n_pix, per):
            p1 = min(n_pix, p0 + per)
            d_c, s_c, g_c = self._chunk(mi, dr, p0, p1, theta, led, len(keys), gt)
            diff[:, p0:p1] = d_c
            spec[:, p0:p1] = s_c
            if gt:
                gt_parts.append(g_c)
        out = {"diffuse": {k: diff[i].reshape(H, W, 3) for i, k in enumerate(keys)},
               "specular": {k: spec[i].reshape(H, W, 3) for i, k in enumerate(keys)}}
        if gt:
            for n in GT_NAMES:
                a = np.concatenate([g[n] for g in gt_parts], axis=0)
                gts[n] = a.reshape((H, W) + a.shape[1:]) if a.ndim > 1 else a.reshape(H, W)
            out["gt"] = gts
        return out

    def _led_arrays(self, mi, lit, Wl):
        """LED data of the lit LEDs and the pattern features accumulated in the loop.

        Patterns affine in the unit direction per group (full, gradients, complements) are
        accumulated in the 8-term basis mask_g(l) * (1, w_x, w_y, w_z) and combined after the
        loop (exact: patterns are linear in the LED intensities); any other set of patterns
        (e.g. OLAT) accumulates one weight row per pattern.
        """
        d = self.dome
        f32 = lambda a: np.ascontiguousarray(a, np.float32)
        lit, clusters = _clusters(d, lit, "all" if self.led_sampling == "all" else "unit")
        pos, nrm, pol = d.led_pos[lit], d.led_normal[lit], d.led_pol_axis[lit]
        out = {
            "n": len(lit),
            "pos": mi.Point3f(f32(pos[:, 0]), f32(pos[:, 1]), f32(pos[:, 2])),
            "nrm": mi.Vector3f(f32(nrm[:, 0]), f32(nrm[:, 1]), f32(nrm[:, 2])),
            "pol": mi.Vector3f(f32(pol[:, 0]), f32(pol[:, 1]), f32(pol[:, 2])),
        }
        if clusters is not None:
            start, size = clusters
            out["gid"] = mi.UInt32(_vis.cluster_ids(d, lit[start]).astype(np.uint32)) if len(start) else None
            out["n_clusters"] = len(start)
            # interleaved: each of a pixel's `split` sample classes takes every split-th cluster (see _pick)
            out["n_loop"] = -(-len(start) // self.split) if self.led_sampling == "interleaved" else len(start)
            out["start"], out["size"] = mi.UInt32(start.astype(np.uint32)), mi.UInt32(size.astype(np.uint32))
        else:
            out["n_loop"] = len(lit)
            out["gid"] = mi.UInt32(_vis.cluster_ids(d, lit).astype(np.uint32)) if len(lit) else None
        W = Wl[:, lit]
        wdir = d.unit_dir[d.led_unit[lit]]
        g1 = (d.led_group[lit] == 1).astype(np.float64)
        base = np.concatenate([np.ones((len(lit), 1)), wdir], axis=1)
        A = np.concatenate([base * (1 - g1)[:, None], base * g1[:, None]], axis=1)  # (Ll, 8)
        coef = np.linalg.lstsq(A, W.T, rcond=None)[0].T if len(lit) else np.zeros((W.shape[0], 8))
        fit_ok = len(lit) > 0 and np.abs(A @ coef.T - W.T).max() <= 1e-6 * max(np.abs(W).max(), 1e-30)
        if fit_ok and W.shape[0] > 8:
            out["mode"] = "basis"
            out["coef"] = coef.astype(np.float64)                 # (K, 8)
            out["g1"] = mi.Float(f32(g1))
            out["wdir"] = mi.Vector3f(f32(wdir[:, 0]), f32(wdir[:, 1]), f32(wdir[:, 2]))
            out["m"] = 8
        else:
            out["mode"] = "rows"
            out["coef"] = np.eye(W.shape[0])
            out["w"] = [mi.Float(f32(W[k])) for k in range(W.shape[0])]
            out["m"] = W.shape[0]
        return out

    # ------------------------------------------------------------------ the kernel, in steps
    def _chunk(self, mi, dr, p0, p1, theta, led, K, want_gt):
        """Pixels [p0, p1): primary hits, materials, shading frame, analyzer, the LED loop, outputs."""
        ray = self._primary_hits(mi, dr, p0, p1)
        sel = None
        if self.compact:
            # the hit lanes alone: their rays again (same jitter, same hits), all later steps on them
            sel = dr.compress(ray.valid)
            ray = self._primary_hits(mi, dr, p0, p1, sel)
        mat = self._materials(mi, dr, ray)
        sh = self._shading_frame(mi, dr, ray, mat)
        ana = self._analyzer(mi, dr, ray, sh, mat, theta)
        acc_d, acc_s = self._led_loop(mi, dr, ray, mat, sh, ana, led, K)
        return self._outputs(mi, dr, p0, p1, ray, mat, sh, led, K, acc_d, acc_s, want_gt, sel)

    def _const(self, tp, v):
        """A per-pass constant (camera, analyzer, LED count): an opaque Dr.Jit value on the ``unit`` path, so
        one compiled kernel serves every camera and pattern; a literal on the original path (unchanged)."""
        if self.led_sampling in _CLUSTERED:
            import drjit as dr

            return dr.opaque(tp, v)
        return tp(v) if tp.__name__.startswith("UInt") else float(v)

    # ---- primary hits
    def _primary_hits(self, mi, dr, p0, p1, sel=None) -> _Primary:
        """One camera ray per sample (jittered box filter, or the pixel centre), traced to its first hit;
        ``sel`` (UInt32 sample indices within the chunk): those samples only."""
        cam, spp = self.camera, self.spp
        idx = dr.arange(mi.UInt32, (p1 - p0) * spp) if sel is None else sel
        n = dr.width(idx)
        u32, f32 = (lambda v: self._const(mi.UInt32, v)), (lambda v: self._const(mi.Float, v))  # noqa: E731
        pix = u32(p0) + idx // spp
        row, col = pix // u32(cam.width), pix % u32(cam.width)
        if self.pixel_centres:
            x, y = mi.Float(col), mi.Float(row)
        else:
            gidx = u32(p0 * spp) + idx
            ju = mi.sample_tea_float32(gidx, mi.UInt32(2 * self.seed + 1))
            jv = mi.sample_tea_float32(gidx, mi.UInt32(2 * self.seed + 2))
            if self.stratified:
                # jittered strata: sample s of a pixel lies uniformly in cell (s mod a, s div a) of an a x b grid
                a, b = _strata(spp)
                s = idx % spp
                ju = (mi.Float(s % a) + ju) * (1.0 / a)
                jv = (mi.Float(s // a) + jv) * (1.0 / b)
            x = mi.Float(col) + ju - 0.5
            y = mi.Float(row) + jv - 0.5
        Kc = cam.K
        dc = mi.Vector3f((x - f32(Kc[0, 2])) / f32(Kc[0, 0]), (y - f32(Kc[1, 2])) / f32(Kc[1, 1]), 1.0)
        R = cam.R
        ax = [mi.Vector3f(*[f32(v) for v in R[i]]) for i in range(3)]
        d = dr.normalize(ax[0] * dc.x + ax[1] * dc.y + ax[2] * dc.z)
        C = mi.Point3f(*[f32(v) for v in cam.center])
        si = self._scene.ray_intersect(mi.Ray3f(C, d))
        return _Primary(n, pix, idx % spp, d, C, ax, si, si.is_valid())

    # ---- materials
    def _materials(self, mi, dr, ray: _Primary) -> _Hit:
        """Material values at the hits, from each shape's textures (defaults where nothing is hit)."""
        si, valid = ray.si, ray.valid
        alb = mi.Color3f(0.0)
        rho_s = mi.Float(0.0)
        alpha = mi.Float(0.3)
        eta = mi.Float(1.4)
        nmap = mi.Color3f(0.5, 0.5, 1.0)
        has_nmap = mi.Bool(False)
        part = mi.UInt32(0)
        for i, m in enumerate(self._mats):
            on = valid & (si.shape == m.ptr)
            alb = dr.select(on, _eval(mi, m.albedo, si, on, 3), alb)
            rho_s = dr.select(on, _eval(mi, m.specular, si, on, 1), rho_s)
            alpha = dr.select(on, _eval(mi, m.roughness, si, on, 1), alpha)
            eta = dr.select(on, m.eta, eta)
            part = dr.select(on, i + 1, part)
            if m.normal is not None:
                nmap = dr.select(on, _eval(mi, m.normal, si, on, 3), nmap)
                has_nmap |= on
        return _Hit(alb, rho_s, dr.maximum(alpha, 1e-4), eta, nmap, has_nmap, part)

    # ---- shading frame
    def _shading_frame(self, mi, dr, ray: _Primary, mat: _Hit) -> _Shading:
        """Mitsuba's ``normalmap``: frame from dp/du, ``flip_invalid_normals``, terminator shadowing."""
        si, valid = ray.si, ray.valid
        n_s = si.sh_frame.n
        t_s = dr.normalize(si.dp_du - n_s * dr.dot(n_s, si.dp_du))
        b_s = dr.cross(n_s, t_s)
        v = -ray.d
        nl = mi.Vector3f(mat.nmap.x, mat.nmap.y, mat.nmap.z) * 2.0 - 1.0
        # flip_invalid_normals: mirror the tangent part if the perturbed normal faces away from the camera
        v_loc = mi.Vector3f(dr.dot(v, t_s), dr.dot(v, b_s), dr.dot(v, n_s))
        flip = v_loc.z * dr.dot(v_loc, nl) <= 0.0
        nl = dr.normalize(dr.select(flip, mi.Vector3f(-nl.x, -nl.y, nl.z), nl))
        nrm = dr.normalize(t_s * nl.x + b_s * nl.y + n_s * nl.z)
        nrm = dr.select(valid, nrm, n_s)
        # the shadowing function (Conty Estevez et al. 2019): alpha^2 from the tilt
        nz2 = dr.maximum(nl.z * nl.z, 1e-12)
        sh_a2 = dr.select(mat.has_nmap, dr.minimum(0.125 * dr.maximum(1.0 - nz2, 0.0) / nz2, 1.0), 0.0)
        cos_v = dr.dot(nrm, v)
        front = valid & (cos_v > 0.0)
        frame = mi.Frame3f(nrm)
        ggx = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, mat.alpha, False)
        return _Shading(n_s, nrm, v, cos_v, front, sh_a2, frame, frame.to_local(v), ggx)

    # ---- analyzer
    def _analyzer(self, mi, dr, ray: _Primary, sh: _Shading, mat: _Hit, theta) -> _Analyzer:
        """The analyzer axis in the Stokes frame of the ray, and the diffuse light's exit factor through it."""
        rs_o, rp_o = _fresnel(mi, dr, sh.cos_v, mat.eta)
        Ts_o, Tp_o = 1.0 - rs_o * rs_o, 1.0 - rp_o * rp_o
        if theta is None:
            return _Analyzer(None, 0.5 * (Ts_o + Tp_o))
        d = ray.d
        up = -ray.ax[1]
        xs = dr.normalize(dr.cross(d, up))
        ys = dr.cross(-d, xs)
        th = math.radians(float(theta))
        a_hat = xs * self._const(mi.Float, math.cos(th)) + ys * self._const(mi.Float, math.sin(th))
        so = dr.cross(sh.nrm, sh.v)
        so2 = dr.squared_norm(so)
        qs = dr.select(so2 > 1e-12, dr.square(dr.dot(a_hat, so)) / dr.maximum(so2, 1e-30), 0.5)
        return _Analyzer(a_hat, 0.5 * (Tp_o + (Ts_o - Tp_o) * qs))

    # ---- LED term
    def _led_term(self, mi, dr, ray: _Primary, mat: _Hit, sh: _Shading, ana: _Analyzer, led, j, act=None, c=None):
        """(diffuse, specular) radiance factors that LED j adds at every hit (0 where it is shadowed;
        ``act``: Bool, lanes that evaluate an LED in this iteration, None = all; ``c``: the loop's cluster
        (or LED) index, whose global cluster id reads the visibility cache when one is set)."""
        P, nrm, v, eta = ray.si.p, sh.nrm, sh.v, mat.eta
        q = dr.gather(mi.Point3f, led["pos"], j)
        ln = dr.gather(mi.Vector3f, led["nrm"], j)
        e = dr.gather(mi.Vector3f, led["pol"], j)
        dl = q - P
        dist2 = dr.squared_norm(dl)
        l = dl * dr.rsqrt(dist2)
        cos_led = -dr.dot(ln, l)
        cos_l = dr.dot(nrm, l)
        ok = sh.front & (cos_l > 0.0) & (dr.dot(sh.n_s, l) * cos_l > 0.0)
        if act is not None:
            ok &= act
        if self.led_model == "disk":
            ok &= cos_led > 0.0
        if self.visibility is None:
            ok &= ~self._scene.ray_test(ray.si.spawn_ray_to(q), ok)
            vis = None
        else:
            g = dr.gather(mi.UInt32, led["gid"], c, ok)
            vis = _vis.lookup(mi, dr, self.visibility, led["vpos"], dr.maximum(mat.part, 1) - 1, ray.si.prim_index,
                              P, g, ok)
        cz2 = dr.maximum(dr.square(dr.dot(sh.n_s, l)), 1e-12)
        emit = cos_led / dist2 if self.led_model == "disk" else 1.0 / dist2
        E = 0.5 * emit * (2.0 / (1.0 + dr.sqrt(1.0 + sh.sh_a2 * dr.maximum(1.0 - cz2, 0.0) / cz2)))
        ep = dr.normalize(e - l * dr.dot(e, l))   # field of the LED after its polarizer, perpendicular to the ray
        # diffuse: polarized transmission in
        rs_i, rp_i = _fresnel(mi, dr, cos_l, eta)
        Ts_i, Tp_i = 1.0 - rs_i * rs_i, 1.0 - rp_i * rp_i
        sd = dr.cross(nrm, l)
        sd2 = dr.squared_norm(sd)
        qd = dr.select(sd2 > 1e-12, dr.square(dr.dot(ep, sd)) / dr.maximum(sd2, 1e-30), 0.5)
        dval = E * cos_l * (1.0 / math.pi) * (Tp_i + (Ts_i - Tp_i) * qd) * ana.d_out
        # specular: Fresnel on the microfacet h, GGX D and Smith G in the shading frame
        h = dr.normalize(l + v)
        hl = dr.dot(h, l)
        h_loc = sh.frame.to_local(h)
        val = sh.ggx.eval(h_loc) * sh.ggx.G(sh.v_loc, sh.frame.to_local(l), h_loc) / (4.0 * sh.cos_v)
        r_s, r_p = _fresnel(mi, dr, hl, eta)
        s = dr.cross(l, v)
        s = dr.select(dr.squared_norm(s) > 1e-12, s, dr.cross(l, ep))
        s = dr.normalize(s)
        p_in = dr.cross(s, -l)
        p_out = dr.cross(s, v)
        Eo = s * (r_s * dr.dot(ep, s)) + p_out * (r_p * dr.dot(ep, p_in))
        pol_term = dr.squared_norm(Eo) if ana.a_hat is None else dr.square(dr.dot(Eo, ana.a_hat))
        sval = E * val * pol_term
        if vis is not None:
            dval, sval = dval * vis, sval * vis
        return dr.select(ok, dval, 0.0), dr.select(ok, sval, 0.0)

    def _pick(self, mi, dr, ray: _Primary, led, j):
        """(LED index, weight, active lanes) evaluated by loop iteration j: LED j itself; with unit
        sampling the member (s + o + j) mod size of cluster j (o a hash of the pixel and the seed),
        weighted by the cluster's size; interleaved, cluster c = j spp + ((s + o2) mod spp) (o2 a
        second hash), so a pixel's spp samples together take every cluster once, each weighted by
        its size times spp (lanes with c beyond the last cluster take none)."""
        if "start" not in led:
            return j, None, None, j
        o, o2 = mi.sample_tea_32(ray.pix, mi.UInt32((0x9E3779B9 + self.seed) & 0xFFFFFFFF))
        act, scale = None, None
        if self.led_sampling == "interleaved":
            q = self._const(mi.UInt32, self.split)
            j = j * q + (ray.s + o2) % q
            act = j < self._const(mi.UInt32, led["n_clusters"])
            scale = float(self.split)
        size = dr.maximum(dr.gather(mi.UInt32, led["size"], j, act if act is not None else True), 1)  # masked: 0
        r = (ray.s + o + j) % size
        li = dr.gather(mi.UInt32, led["start"], j, act if act is not None else True) + r
        wgt = mi.Float(size)
        return li, (wgt if act is None else wgt * scale), act, j

    @staticmethod
    def _led_features(mi, dr, led, j) -> list:
        """LED j's weights in the accumulated basis (see :meth:`_led_arrays`)."""
        if led["mode"] == "basis":
            g1 = dr.gather(mi.Float, led["g1"], j)
            wd = dr.gather(mi.Vector3f, led["wdir"], j)
            base = [1.0, wd.x, wd.y, wd.z]
            return [b * (1.0 - g1) for b in base] + [b * g1 for b in base]
        return [dr.gather(mi.Float, w, j) for w in led["w"]]

    def _led_loop(self, mi, dr, ray: _Primary, mat: _Hit, sh: _Shading, ana: _Analyzer, led, K):
        """Accumulate every lit LED's term into the M basis features (a Dr.Jit loop, one LED per iteration)."""
        n, M, nled = ray.n, led["m"], led["n_loop"]

        def body(j, acc_d, acc_s):
            li, wgt, act, c = self._pick(mi, dr, ray, led, j)
            dval, sval = self._led_term(mi, dr, ray, mat, sh, ana, led, li, act, c)
            if wgt is not None:
                dval, sval = dval * wgt, sval * wgt
            feats = self._led_features(mi, dr, led, li)
            acc_d = [a + f * dval for a, f in zip(acc_d, feats)]
            acc_s = [a + f * sval for a, f in zip(acc_s, feats)]
            return j + 1, acc_d, acc_s

        zero = lambda: dr.zeros(mi.Float, n)  # noqa: E731
        state = (dr.zeros(mi.UInt32, n), [zero() for _ in range(M)], [zero() for _ in range(M)])
        if K and nled and n:
            bound = self._const(mi.UInt32, nled)
            _, acc_d, acc_s = dr.while_loop(state, lambda j, a, b: j < bound, body)
            return acc_d, acc_s
        return state[1], state[2]

    # ---- outputs
    def _outputs(self, mi, dr, p0, p1, ray: _Primary, mat: _Hit, sh: _Shading, led, K, acc_d, acc_s, want_gt,
                 sel=None):
        """Per-pattern images from the features, box-filtered to pixels, and the ground-truth buffers
        (``sel``: the chunk's sample index of each lane when compacted; the others are zero)."""
        spp, n, si, P = self.spp, ray.n, ray.si, ray.si.p
        zero = lambda: dr.zeros(mi.Float, n)  # noqa: E731
        inv = 1.0 / spp
        fr = mi.Float(sh.front)
        coef = led["coef"]
        if K and not led["n"]:
            acc_d, acc_s = [zero() for _ in range(K)], [zero() for _ in range(K)]
            coef = np.eye(K)
        d_out_l, s_out_l = [], []
        for k in range(K):
            ad = sum((acc_d[m] * float(coef[k, m]) for m in range(len(acc_d)) if coef[k, m] != 0.0), zero())
            as_ = sum((acc_s[m] * float(coef[k, m]) for m in range(len(acc_s)) if coef[k, m] != 0.0), zero())
            d_out_l.append(mat.alb * (ad * fr))
            s_out_l.append(mi.Color3f(mat.rho_s * as_ * fr))
        # evaluate the LED loop once for every output before the per-pixel reductions (each
        # block_sum would otherwise re-run the loop for its own input)
        per_sample = [d_out_l, s_out_l]
        if want_gt:
            per_sample += [mat.alb, mat.rho_s, mat.alpha, sh.nrm, si.n, P, si.uv, ray.valid, mat.part]
        dr.eval(*per_sample)
        ex = (lambda a: a) if sel is None else _expander(mi, dr, sel, (p1 - p0) * spp)
        # box filter: mean of the spp samples of each pixel
        red = lambda a: dr.block_sum(ex(a), spp) * inv  # noqa: E731
        res_d = np.zeros((K, p1 - p0, 3), np.float32)
        res_s = np.zeros((K, p1 - p0, 3), np.float32)
        outs = [red(c) for k in range(K) for c in (d_out_l[k], s_out_l[k])]
        gt_vals = self._gt_buffers(mi, dr, p0, p1, ray, mat, sh, ex) if want_gt else {}
        dr.eval(outs, gt_vals)
        for k in range(K):
            res_d[k] = _np3(outs[2 * k])
            res_s[k] = _np3(outs[2 * k + 1])
        gt_np = {}
        for name, val in gt_vals.items():
            a = np.asarray(val)
            if a.ndim == 2 and a.shape[0] in (2, 3) and name not in ("part",):
                a = a.T
            gt_np[name] = np.ascontiguousarray(a, dtype=np.uint32 if name == "part" else np.float32)
        return res_d, res_s, gt_np

    def _gt_buffers(self, mi, dr, p0, p1, ray: _Primary, mat: _Hit, sh: _Shading, ex) -> dict:
        """The :data:`GT_NAMES` buffers: hit-weighted means over each pixel's samples
        (``ex``: per-lane values to the chunk's full sample width)."""
        spp, si, P = self.spp, ray.si, ray.si.p
        vf = ex(mi.Float(ray.valid))
        hits = dr.block_sum(vf, spp)
        norm_ = lambda a: dr.block_sum(ex(a) * vf, spp) / dr.maximum(hits, 1.0)  # noqa: E731
        uvf = mi.Vector2f(si.uv.x, 1.0 - si.uv.y)
        depth = dr.dot(P - ray.C, ray.ax[2])
        return {"alpha": hits * (1.0 / spp), "albedo": norm_(mat.alb), "specular": norm_(mat.rho_s),
                "roughness": norm_(mat.alpha), "normal": norm_(sh.nrm), "geo_normal": norm_(si.n),
                "position": norm_(mi.Vector3f(P)), "uv": norm_(uvf), "depth": norm_(depth),
                "part": dr.gather(mi.UInt32, ex(mat.part), dr.arange(mi.UInt32, p1 - p0) * spp)}


def _np3(c) -> np.ndarray:
    a = np.asarray(c, np.float32)
    return a.T if a.shape[0] == 3 else a


# ---------------------------------------------------------------------------- module API


def render_subframes(dome, camera, content: ContentSource, subframes: Sequence[Subframe] | None = None, *,
                     frame_start: float = 0.0, static: bool = False, spp: int = 4, seed: int = 0,
                     components: bool = False, renderer: FastRenderer | None = None):
    """Fast images of the subframes of one frame as seen by ``camera`` (through its analyzer).

    Args:
        dome, camera: the stage and one camera (use ``camera.scaled(s)`` for small images).
        content: a :class:`SceneContent` (static) or ``t -> SceneContent`` (moving performer).
        subframes: which subframes (default: the whole schedule).
        frame_start: the frame's start time, seconds.
        static: all subframes at ``frame_start`` (one pass for all patterns); otherwise one pass
            per distinct subframe time.
        spp: pixel samples; seed: jitter seed.
        components: also return the diffuse and specular parts.

    Returns:
        ``{subframe.name: float32 (H, W, 3)}`` linear radiance; with ``components`` a tuple
        ``(images, diffuse, specular)`` of such dicts.
    """
    subs = list(subframes) if subframes is not None else schedule_subframes(dome)
    by_time: dict[float, list[Subframe]] = {}
    for s in subs:
        t = frame_start if static else frame_start + s.time_offset
        by_time.setdefault(t, []).append(s)
    r = renderer
    imgs, dif, spe = {}, {}, {}
    for t, group in by_time.items():
        c = content_at(content, t)
        if r is None:
            r = FastRenderer(dome, camera, c, spp=spp, seed=seed)
        else:
            r.set_content(c)
        res = r.render([s.spec for s in group])
        for s in group:
            k = spec_key(s.spec)
            dif[s.name], spe[s.name] = res["diffuse"][k], res["specular"][k]
            imgs[s.name] = dif[s.name] + spe[s.name]
    order = [s.name for s in subs]
    imgs = {n: imgs[n] for n in order}
    if components:
        return imgs, {n: dif[n] for n in order}, {n: spe[n] for n in order}
    return imgs


def render_gt(dome, camera, content: ContentSource, *, t: float = 0.0, spp: int = 4, seed: int = 0,
              specs: Sequence | None = None, analyzer_deg: float | None | str = "camera") -> dict:
    """Ground-truth buffers of one view at time ``t`` (box-filtered over ``spp`` samples).

    Returns a dict (H, W = camera size):
        alpha: float32 (H, W) coverage, the fraction of pixel samples that hit a surface.
        albedo: float32 (H, W, 3) rho_d; specular: (H, W) rho_s; roughness: (H, W) GGX alpha.
        normal: float32 (H, W, 3) world shading normal (normal map applied), unit before averaging.
        geo_normal: float32 (H, W, 3) world geometric normal.
        position: float32 (H, W, 3) world position, metres.
        uv: float32 (H, W, 2) texture coordinates, OBJ convention (v up).
        depth: float32 (H, W) z-depth along the camera's optical axis, metres (not ray distance).
        part: uint32 (H, W) 1 + index of the shape hit by the pixel's first sample (0 = none).
        (all but alpha/part are averages over the samples that hit, 0 where none did)
        diffuse / specular: ``{(pattern, group): float32 (H, W, 3)}`` pure-diffuse and
            pure-specular radiance of those lighting conditions (default: every condition of the
            schedule) through the camera's analyzer.
    """
    c = content_at(content, t)
    r = FastRenderer(dome, camera, c, spp=spp, seed=seed)
    if specs is None:
        specs = [s.spec for s in schedule_subframes(dome)]
    res = r.render(specs, gt=True, analyzer_deg=analyzer_deg)
    out = dict(res["gt"])
    out["diffuse"], out["specular"] = res["diffuse"], res["specular"]
    return out
