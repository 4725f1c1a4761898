"""Noise-free Mitsuba renders of test scenes under the dome's patterns, for the capture math's tests.

The capture stage (``diffcap.capture``) renders real datasets; this module renders the small,
exactly controlled scenes the recovery is unit-tested on (a sphere or a mesh under point LEDs,
diffuse-only and specular-only materials rendered apart, so the separated truth is known).

Rendering: a Python integrator (``diffcap_patterns``) loops over *every* LED for each camera
sample (deterministic next-event estimation; point LEDs need no light sampling), traces a shadow
ray, evaluates the BSDF and accumulates the LED's contribution into K pattern outputs with the
weights ``W[k, l]`` (LED l's radiant intensity in pattern k). All K patterns share the samples,
so outputs are exactly linear in the pattern (gradient + complement = full to float precision).
Mitsuba must be initialised with ``mitsuba_env.init("rgb")`` first.

Polarization model of the composed subframes (docs/MITSUBA_FINDINGS.md, polarized rendering; measured with polarizer
sheets): the cross-polarized image holds ``t_depol`` (= 1/2) of the depolarized diffuse light and
no specular; the parallel-polarized image holds the same diffuse part plus the full specular.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.structures import Mesh
from ..stage.schedule import led_intensities, subframes
from ..stage.config import SubframeSpec

PATTERNS = ("full", "gx", "gy", "gz", "gxc", "gyc", "gzc")
"""the seven photometric patterns (Ma et al. 2007), in the order used across diffcap.recover"""

_REGISTERED = False


def _register():
    global _REGISTERED
    import drjit as dr
    import mitsuba as mi

    if _REGISTERED:
        return

    class PatternIntegrator(mi.SamplingIntegrator):
        """Direct lighting from every emitter, weighted into K pattern outputs (AOVs)."""

        def __init__(self, props):
            super().__init__(props)
            self.K = props.get("patterns", 1)
            self.W = mi.Float(0.0)  # (K * n_emitters,), set by set_weights()

        def set_weights(self, W: np.ndarray):
            self.W = mi.Float(np.ascontiguousarray(W, np.float32).ravel())
            self.n = int(W.shape[1])

        def aov_names(self):
            return [f"p{k:02d}.{c}" for k in range(self.K) for c in "RGB"]

        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = scene.ray_intersect(ray, active)
            valid = active & si.is_valid()
            bsdf = si.bsdf(ray)
            ctx = mi.BSDFContext()
            emitters = scene.emitters_dr()
            K, n, W = self.K, self.n, self.W
            acc = [mi.Color3f(0.0) for _ in range(K)]
            j = mi.UInt32(0)
            u2 = mi.Point2f(0.5, 0.5)
            # A Python-unrolled loop would trace n emitters into one kernel; a symbolic loop keeps it small.
            acc = _loop(dr, mi, scene, si, bsdf, ctx, emitters, W, K, n, j, u2, valid, acc)
            flat = []
            for k in range(K):
                flat += [acc[k].x, acc[k].y, acc[k].z]
            return acc[0], valid, flat

    mi.register_integrator("diffcap_patterns", lambda props: PatternIntegrator(props))
    _REGISTERED = True


def _loop(dr, mi, scene, si, bsdf, ctx, emitters, W, K, n, j, u2, valid, acc):
    def cond(j, *acc):
        return j < n

    def body(j, *acc):
        em = dr.gather(mi.EmitterPtr, emitters, j, valid)
        ds, spec = em.sample_direction(si, u2, valid)
        ok = valid & (ds.pdf > 0)
        vis = ok & ~scene.ray_test(si.spawn_ray_to(ds.p), ok)
        f = bsdf.eval(ctx, si, si.to_local(ds.d), vis)
        c = dr.select(vis, f * spec, 0.0)
        new = [acc[k] + dr.gather(mi.Float, W, k * n + j, valid) * c for k in range(K)]
        return (j + 1, *new)

    out = dr.while_loop(state=(j, *acc), cond=cond, body=body, labels=["j"] + [f"a{k}" for k in range(K)])
    return list(out[1:])


@dataclass(frozen=True)
class Material:
    """A test material; diffuse and specular parts are rendered separately.

    Fields:
        albedo: linear RGB diffuse albedo rho_d (Lambertian ``diffuse`` BSDF), or a float32
            (H, W, 3) texture in the mesh's UV image convention (row 0 = v = 1).
        specular: specular intensity rho_s (scale of a GGX ``roughplastic`` lobe, IOR ``ior``).
        roughness: GGX alpha.
        ior: interior IOR of the specular layer (1.4 = skin).
    """

    albedo: tuple[float, float, float] | np.ndarray = (0.6, 0.45, 0.35)
    specular: float = 1.0
    roughness: float = 0.15
    ior: float = 1.4


def _bitmap(img):
    import mitsuba as mi

    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(img, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "clamp"}


def bsdf_dicts(mat: Material) -> tuple[dict, dict]:
    """(diffuse-only, specular-only) Mitsuba BSDF dicts of a :class:`Material`."""
    alb = np.asarray(mat.albedo, np.float32)
    if alb.ndim == 3:
        # UV image row 0 is v = 1; Mitsuba puts uv = (0, 0) at row 0 and receives (u, 1 - v).
        refl = _bitmap(alb)
    else:
        refl = {"type": "rgb", "value": alb.tolist()}
    diffuse = {"type": "diffuse", "reflectance": refl}
    spec = {"type": "roughplastic", "distribution": "ggx", "alpha": float(mat.roughness),
            "int_ior": float(mat.ior), "ext_ior": 1.0, "nonlinear": False,
            "diffuse_reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]},
            "specular_reflectance": {"type": "rgb", "value": [float(mat.specular)] * 3}}
    return diffuse, spec


def mitsuba_mesh(mesh: Mesh, name: str = "face", bsdf: dict | None = None, part_names=None):
    """A ``mi.Mesh`` of a :class:`Mesh`, split at UV seams, smooth normals of the unsplit mesh."""
    from ..stage.scene import mesh_object

    P, F, UV, N, _ = mesh.render_arrays(part_names)
    return mesh_object(name, P, F, UV, N, bsdf)


def uv_sphere(radius: float = 0.1, n_lat: int = 48, n_lon: int = 96, center=(0.0, 0.0, 0.0)) -> Mesh:
    """A latitude-longitude sphere :class:`Mesh` with a UV seam at u = 0/1 (welded positions).

    u = longitude / 2 pi (0 at -z, increasing toward +x, so the face side +z sits at u = 0.5),
    v = (latitude + 90 deg) / 180 deg (v = 1 at the north pole +y).
    """
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    # positions: poles welded, seam welded
    pos = [np.array([0.0, -1.0, 0.0])]
    index = {}
    for i in range(1, n_lat):
        for j in range(n_lon):
            index[(i, j)] = len(pos)
            th, ph = lat[i], lon[j]
            pos.append(np.array([np.cos(th) * np.sin(ph) * -1.0 * -1.0, np.sin(th), -np.cos(th) * np.cos(ph)]))
    north = len(pos)
    pos.append(np.array([0.0, 1.0, 0.0]))
    P = np.asarray(pos) * radius + np.asarray(center)
    uv = np.stack(np.meshgrid(lon / (2 * np.pi), (lat + np.pi / 2) / np.pi), -1).reshape(-1, 2)  # (n_lat+1)*(n_lon+1)

    def vid(i, j):
        if i == 0:
            return 0
        if i == n_lat:
            return north
        return index[(i, j % n_lon)]

    def tid(i, j):
        return i * (n_lon + 1) + j

    faces, fuv = [], []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = (i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j)
            # counter-clockwise seen from outside (u increases to the right, v up on the surface)
            for tri in ((a, b, c), (a, c, d)):
                vs = [vid(*t) for t in tri]
                if len(set(vs)) < 3:
                    continue
                faces.append(vs)
                fuv.append([tid(*t) for t in tri])
    F = np.asarray(faces, np.int32)
    # orient outward
    p = P - np.asarray(center)
    fn = np.cross(p[F[:, 1]] - p[F[:, 0]], p[F[:, 2]] - p[F[:, 0]])
    if (np.einsum("ij,ij->i", fn, p[F].mean(1)) < 0).mean() > 0.5:
        F = F[:, ::-1].copy()
        fuv = np.asarray(fuv)[:, ::-1]
    return Mesh(P.astype(np.float32), F, uv.astype(np.float32), np.asarray(fuv, np.int32), {"skin": np.arange(len(F), dtype=np.int32)})


def pattern_weights(dome, specs) -> np.ndarray:
    """float32 (K, L) LED radiant intensities (W/sr) of a list of :class:`SubframeSpec`."""
    return np.stack([led_intensities(dome, s) for s in specs]).astype(np.float32)


def photometric_specs(groups=("lat", "lon")) -> list[SubframeSpec]:
    """The 14 photometric (pattern, group) specs, pattern-major within each group: group-major order."""
    return [SubframeSpec(p, g) for g in groups for p in PATTERNS]


class PatternScene:
    """A loaded scene (one ``shape`` dict entry + every LED as a point emitter) rendered under patterns.

    Build once, then :meth:`render` any (K, L) weights and :meth:`translate` the shape between
    renders (moving content) without reloading the 876 emitters.
    """

    def __init__(self, dome, camera, shape: dict):
        import mitsuba as mi

        from ..stage.scene import sensor_dict

        _register()
        self.dome = dome
        self._K = None
        self._shape = dict(shape)
        self._base = {"type": "scene", "sensor": sensor_dict(camera, spp=1)}
        for i in range(dome.n_leds):
            self._base[f"led{i:04d}"] = {"type": "point", "position": dome.led_pos[i].tolist(),
                                         "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
        self._scene = None
        self._mi = mi

    def _load(self, K: int):
        mi = self._mi
        d = _center_sampler(dict(self._base, integrator={"type": "diffcap_patterns", "patterns": K}))
        d["sensor"] = dict(d["sensor"])
        d.update(self._shape)
        self._scene = mi.load_dict(d, optimize=False)
        self._K = K
        self._params = mi.traverse(self._scene)
        pos = np.array([_point_pos(e) for e in self._scene.emitters()])
        self._order = _match_leds(pos, self.dome.led_pos)
        self._T0 = {k: np.array(self._params[k].matrix, np.float64).reshape(4, 4) for k in self._params.keys()
                    if k.endswith("to_world") and k.split(".")[0] in self._shape}

    def translate(self, offset) -> None:
        """Move every shape by ``offset`` (metres) from its initial placement."""
        if self._scene is None:
            raise RuntimeError("render once before translating")
        mi = self._mi
        for k, T0 in self._T0.items():
            M = T0.copy()
            M[:3, 3] += np.asarray(offset, np.float64)
            self._params[k] = mi.Transform4f(M.tolist())
        self._params.update()

    def render(self, W: np.ndarray) -> np.ndarray:
        """float32 (K, H, W, 3) images under the pattern weights W float32 (K, L)."""
        K = int(W.shape[0])
        if self._scene is None or K != self._K:
            self._load(K)
        self._scene.integrator().set_weights(W[:, self._order])
        img = np.array(self._mi.render(self._scene, spp=1))
        return np.ascontiguousarray(img[..., 3:3 + 3 * K].reshape(img.shape[0], img.shape[1], K, 3).transpose(2, 0, 1, 3))


def render_patterns(dome, camera, shape: dict, W: np.ndarray) -> np.ndarray:
    """Render a scene (one ``shape`` dict entry, e.g. a sphere or ``mitsuba_mesh``) under K patterns.

    Args:
        dome: the Dome; its LEDs become point emitters.
        camera: a stage Camera (use ``Camera.scaled`` for small images).
        shape: ``{"name": shape_dict_or_object}``.
        W: float32 (K, L) LED intensities per pattern.

    Returns:
        float32 (K, H, W, 3) linear radiance images.
    """
    return PatternScene(dome, camera, shape).render(W)


def _point_pos(e):
    import mitsuba as mi

    params = mi.traverse(e)
    if "position" in params.keys():
        return np.array(params["position"]).ravel()[:3]
    return np.array(e.world_transform().translation()).ravel()[:3]


def _match_leds(pos, led_pos):
    from scipy.spatial import cKDTree

    d, idx = cKDTree(led_pos).query(pos)
    if d.max() > 1e-4:
        raise RuntimeError(f"could not match emitters to LEDs (max distance {d.max():.2e} m)")
    return idx


def _center_sampler(scene: dict) -> dict:
    """One sample at every pixel centre (stratified, no jitter): buffers and shading see the same ray."""
    scene["sensor"]["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    return scene


def render_buffers(camera, shape: dict) -> dict[str, np.ndarray]:
    """Ground-truth buffers from Mitsuba's ``aov`` integrator, one ray through each pixel centre.

    Returns ``{"normal": float32 (H, W, 3) world shading normal, "position": (H, W, 3) metres,
    "uv": (H, W, 2) in the OBJ convention (v up), "mask": float32 (H, W) 1 where the ray hits,
    "albedo": (H, W, 3) the BSDF's diffuse reflectance}``.
    """
    import mitsuba as mi

    from ..stage.scene import sensor_dict

    scene = _center_sampler({"type": "scene", "sensor": sensor_dict(camera, spp=1),
                             "integrator": {"type": "aov", "aovs": "nn:sh_normal,pos:position,uv:uv,dd:depth,al:albedo"}})
    scene.update(shape)
    img = np.array(mi.render(mi.load_dict(scene, optimize=False), spp=1))
    nn, pos, uv, dd, al = img[..., 0:3], img[..., 3:6], img[..., 6:8], img[..., 8], img[..., 9:12]
    mask = (dd > 0).astype(np.float32)
    n = nn / np.maximum(np.linalg.norm(nn, axis=-1, keepdims=True), 1e-12)
    uvo = np.stack([uv[..., 0], 1.0 - uv[..., 1]], -1) * mask[..., None]
    return {"normal": (n * mask[..., None]).astype(np.float32), "position": pos.astype(np.float32),
            "uv": uvo.astype(np.float32), "mask": mask, "albedo": al.astype(np.float32)}


def compose(diffuse: np.ndarray, specular: np.ndarray, t_depol: float = 0.5, t_led: float = 1.0
            ) -> tuple[np.ndarray, np.ndarray]:
    """Polarized stacks from separately rendered parts (the module docstring's analyzer model).

    Args:
        diffuse, specular: float32 (14, H, W, 3) renders of ``photometric_specs()`` (cross group
            first, then parallel group).
        t_depol: analyzer transmission of depolarized light; t_led: LED polarizer transmission.

    Returns:
        (cross, parallel) float32 (7, H, W, 3): cross = t_led t_depol D_cross;
        parallel = t_led (t_depol D_par + S_par).
    """
    cross = t_led * t_depol * diffuse[:7]
    par = t_led * (t_depol * diffuse[7:] + specular[7:])
    return cross.astype(np.float32), par.astype(np.float32)


def render_view(dome, camera, mesh_or_radius, mat: Material, *, t_depol: float = 0.5, t_led: float = 1.0,
                offset=(0.0, 0.0, 0.0)) -> dict[str, np.ndarray]:
    """Cross/parallel pattern stacks and truth of a sphere (radius, float) or a :class:`Mesh`.

    Returns ``{"cross", "parallel": (7, H, W, 3), "diffuse", "specular": (14, H, W, 3) pure parts,
    "normal", "position", "uv", "mask"}`` (buffers as :func:`render_buffers`).
    """
    dif, spe = bsdf_dicts(mat)
    W = pattern_weights(dome, photometric_specs(dome.config.lights.groups))

    def shape(b):
        if isinstance(mesh_or_radius, Mesh):
            m = mesh_or_radius.with_positions(mesh_or_radius.positions + np.asarray(offset, np.float32))
            return {"obj": mitsuba_mesh(m, "obj", b)}
        return {"obj": {"type": "sphere", "radius": float(mesh_or_radius), "center": list(map(float, offset)), "bsdf": b}}

    D = render_patterns(dome, camera, shape(dif), W)
    S = render_patterns(dome, camera, shape(spe), W) if mat.specular > 0 else np.zeros_like(D)
    cross, par = compose(D, S, t_depol, t_led)
    out = {"cross": cross, "parallel": par, "diffuse": D, "specular": S}
    out.update(render_buffers(camera, shape(dif)))
    return out
