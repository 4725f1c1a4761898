"""The asset renderer: a decoded asset (or the ground-truth performer) relit under any lighting.

One code path for everything that renders an asset: evaluation renders of predictions and of the
truth, and the differentiable training loss (:class:`diffcap.asset.render_bridge.PBRRenderer`
builds its scene with :func:`scene_dict`). Mitsuba in an RGB variant (``llvm_ad_rgb`` on CPU),
no torch here.

Content: a :class:`~diffcap.capture.content.SceneContent`, the type the capture renders. An asset
frame becomes one with :func:`asset_content`: the decoded geometry map sampled at the template
mesh's vertex UVs (:func:`vertices_from_geometry_map`, the bilinear rule of
``torch.nn.functional.grid_sample(align_corners=False)``), posed into the world, and the whole PBR
stack (rho_d, rho_s, alpha, tangent-space normal) as the capture's skin material
(:func:`diffcap.capture.materials.part_materials`: ``pplastic`` GGX coat of IOR 1.4 over a
Lambertian base, inside Mitsuba's ``normalmap``).

Lighting (:class:`~diffcap.stage.lighting.LightSpec`, re-exported here; one per render, or several
lit together: :func:`lighting_entries`):

=========  =====================================================================================
kind       meaning
=========  =====================================================================================
envmap     an HDR lat-long EXR (``path``; :func:`write_procedural_envmaps` makes ``sky``,
           ``studio`` and ``sunset``), Mitsuba ``envmap`` (+y up), radiance times ``scale``
point      a point light at ``position`` (metres) of intensity ``intensity`` (W/sr)
area       a square one-sided area light of side ``size`` at ``position`` facing the origin,
           radiance ``intensity`` (W/(sr m^2))
dome       the dome's LEDs lit with a schedule pattern (``pattern``, ``group``) as disks
           (``stage.scene.emitter_dicts``) times :data:`POLARIZER_TRANSMISSION`
olat       one dome LED (``led``), same model
=========  =====================================================================================

The RGB variant does not track polarization: a dome LED's polarizer is its transmission 0.5, and
the coat reflects the LED light as if unpolarized (the mean of the s and p Fresnel reflectances).
The capture's fast renderer follows the polarization; for a camera without analyzer under both
polarization groups the two agree up to that difference (tests/test_evaluation_renderer.py).

Views: any :class:`diffcap.stage.cameras.Camera`: the capture's cameras, or virtual ones
(:meth:`~diffcap.stage.cameras.Camera.pinhole`: crop and novel views, :func:`orbit_camera`).
Images are linear radiance, W/(sr m^2) per RGB channel; emitters are hidden (black background).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import numpy as np

from ..capture.content import SceneContent, ShapeSpec, shape_entries
from ..capture.materials import part_materials
from ..core import exr
from ..core.errors import InputError
from ..core.structures import Mesh, PBRMaps, vertex_normals
from ..dataset import crops
from ..stage.cameras import Camera
from ..stage.lighting import LIGHT_KINDS, LightSpec  # noqa: F401  (re-exported: the renderer's light type)

POLARIZER_TRANSMISSION = 0.5
"""Fraction of an unpolarized LED's power an ideal linear polarizer passes."""

ENVMAP_NAMES = ("sky", "studio", "sunset")
"""The procedural environment maps of :func:`procedural_envmap`."""


@dataclass(frozen=True)
class Render:
    """One render. Fields: rgb float32 (H, W, 3) linear radiance; alpha float32 (H, W) coverage of
    the shapes in [0, 1] (the pixel filter's box average of hit / miss)."""

    rgb: np.ndarray
    alpha: np.ndarray


# ---------------------------------------------------------------------------------------------
# environment maps
def envmap_directions(height: int) -> np.ndarray:
    """World directions float64 (H, 2H, 3) of a lat-long map's texel centres, in Mitsuba's
    ``envmap`` convention (row 0 = +y, u = (1 + atan2(x, -z) / pi) / 2)."""
    H, W = height, 2 * height
    th = np.pi * (np.arange(H) + 0.5) / H
    ph = np.pi * (2 * (np.arange(W) + 0.5) / W - 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    return np.stack([np.sin(T) * np.sin(P), np.cos(T), -np.sin(T) * np.cos(P)], -1)


def _lobe(d: np.ndarray, axis, width_deg: float) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    c = np.clip(d @ a, -1, 1)
    return np.exp(-(np.arccos(c) / np.radians(width_deg)) ** 2)


def procedural_envmap(name: str, height: int = 64) -> np.ndarray:
    """An HDR environment, float32 (H, 2H, 3) linear radiance: ``sky`` (blue sky, ground, a sun
    up-front-left), ``studio`` (dark room, key and fill softboxes, a rim light behind), ``sunset``
    (orange horizon, low sun on the right)."""
    d = envmap_directions(height)
    y = d[..., 1:2]
    if name == "sky":
        sky = np.array([0.25, 0.45, 0.9]) * (1 - y) * 0.5 + np.array([0.9, 0.95, 1.0]) * (1 - np.abs(y)) * 0.5
        ground = np.array([0.12, 0.09, 0.06]) * np.ones_like(y)
        img = np.where(y > 0, sky, ground) + 60.0 * _lobe(d, (-0.4, 0.6, 0.7), 3.0)[..., None] * np.array([1.0, 0.95, 0.85])
    elif name == "studio":
        img = 0.02 * np.ones(d.shape)
        img += 8.0 * _lobe(d, (-0.7, 0.3, 0.65), 14.0)[..., None] * np.array([1.0, 0.97, 0.92])
        img += 2.5 * _lobe(d, (0.8, 0.1, 0.6), 20.0)[..., None] * np.array([0.9, 0.95, 1.0])
        img += 4.0 * _lobe(d, (0.0, 0.4, -0.9), 10.0)[..., None]
    elif name == "sunset":
        hor = np.exp(-(y / 0.15) ** 2)
        img = np.array([0.9, 0.45, 0.15]) * hor + np.array([0.15, 0.2, 0.45]) * np.clip(y, 0, 1)
        img = np.where(y > -0.05, img, np.array([0.05, 0.04, 0.04]))
        img = img + 40.0 * _lobe(d, (0.9, 0.08, 0.4), 3.0)[..., None] * np.array([1.0, 0.6, 0.3])
    else:
        raise InputError(f"unknown procedural environment {name!r} (one of {', '.join(ENVMAP_NAMES)})")
    return np.ascontiguousarray(img, np.float32)


def write_procedural_envmaps(out: str | Path, height: int = 64) -> dict[str, Path]:
    """Write every procedural environment as ``<out>/<name>.exr`` (R, G, B); returns name -> path."""
    out = Path(out)
    return {n: exr.write_exr(out / f"{n}.exr", {"": procedural_envmap(n, height)}) for n in ENVMAP_NAMES}


def load_envmap(path: str | Path) -> np.ndarray:
    """A lat-long HDR EXR -> float32 (H, W, 3); its R, G, B channels (or the first RGB layer).
    Raises InputError for a missing file, no RGB channels, negative or non-finite values."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: environment map not found")
    ch = exr.read_exr(p)
    if all(c in ch for c in "RGB"):
        img = np.stack([ch[c] for c in "RGB"], -1)
    else:
        lay = sorted({k.rsplit(".", 1)[0] for k in ch if k.endswith(".R")})
        if not lay:
            raise InputError(f"{p}: no R, G, B channels (has {sorted(ch)[:6]})")
        img = exr.layer(ch, lay[0], "RGB", source=p)
    img = np.asarray(img, np.float32)
    if not np.isfinite(img).all() or (img < 0).any():
        raise InputError(f"{p}: environment map holds negative or non-finite values")
    return img


# ---------------------------------------------------------------------------------------------
# lights, sensors, content
def light_entries(light: LightSpec, dome=None) -> dict:
    """Scene-dict entries of one lighting condition (``dome`` needed for kinds dome and olat)."""
    import mitsuba as mi

    s = float(light.scale)
    if light.kind == "envmap":
        return {"env": {"type": "envmap", "bitmap": mi.Bitmap(load_envmap(light.path)), "scale": s}}
    if light.kind == "point":
        return {"light": {"type": "point", "position": [float(x) for x in light.position],
                          "intensity": {"type": "rgb", "value": [s * float(x) for x in light.intensity]}}}
    if light.kind == "area":
        T = mi.ScalarTransform4f
        p = [float(x) for x in light.position]
        up = [0.0, 1.0, 0.0] if abs(p[1]) < 0.9 * np.linalg.norm(p) else [0.0, 0.0, 1.0]
        return {"light": {"type": "rectangle",
                          "to_world": T().look_at(origin=p, target=[0, 0, 0], up=up) @ T().scale(0.5 * light.size),
                          "emitter": {"type": "area", "radiance": {"type": "rgb",
                                                                   "value": [s * float(x) for x in light.intensity]}}}}
    if light.kind in ("dome", "olat"):
        from ..stage.config import SubframeSpec
        from ..stage.scene import emitter_dicts
        from ..stage.schedule import led_intensities

        if dome is None:
            raise InputError(f"light {light.label}: a dome light needs the dome (pass dome=)")
        if light.kind == "dome":
            I = led_intensities(dome, SubframeSpec(light.pattern, light.group))
        else:
            if not 0 <= light.led < dome.n_leds:
                raise InputError(f"light {light.label}: LED index {light.led} out of range 0..{dome.n_leds - 1}")
            I = np.zeros(dome.n_leds)
            I[light.led] = dome.config.lights.led_intensity
        return emitter_dicts(dome, I * (POLARIZER_TRANSMISSION * s), model="disk")
    raise InputError(f"unknown light kind {light.kind!r} (envmap, point, area, dome, olat)")


def lighting_entries(light, dome=None) -> dict:
    """Scene-dict entries of one :class:`LightSpec` or of several lit together (a sequence, e.g. a
    training set's crop lights): each light's entries, keys prefixed ``l<k>_`` when there are several."""
    if isinstance(light, LightSpec):
        return light_entries(light, dome)
    lights = list(light)
    if not lights:
        raise InputError("no light given")
    if len(lights) == 1:
        return light_entries(lights[0], dome)
    return {f"l{k}_{key}": v for k, L in enumerate(lights) for key, v in light_entries(L, dome).items()}


def sensor_entry(camera, spp: int, seed: int = 0) -> dict:
    """A Mitsuba sensor (RGBA film, box filter) for a stage or a virtual (crop, novel-view) camera."""
    from ..stage.scene import sensor_dict

    near = {"near_clip": crops.CROP_NEAR_CLIP} if camera.kind == "virtual" else {}
    return sensor_dict(camera, spp=spp, seed=seed, film={"pixel_format": "rgba"}, **near)


def orbit_centre(target, distance: float, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """A point float64 (3,) at ``distance`` from ``target``, azimuth about +y (0 = +z), elevation up."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.asarray(target, np.float64) + distance * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])


def orbit_camera(target, distance: float, azimuth_deg: float, elevation_deg: float, fov_deg: float,
                 size: int) -> Camera:
    """A novel view: a square camera at :func:`orbit_centre` looking at ``target``."""
    return crops.look_at_camera(orbit_centre(target, distance, azimuth_deg, elevation_deg), target, fov_deg, size)


def faces_in_box(mesh: Mesh, box) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part of ``mesh`` a geometry map covers: split at UV seams, faces whose three corners
    lie in ``box`` = (u0, v0, u1, v1), vertices re-indexed. Returns (positions (M, 3), faces (F', 3), uv (M, 2))."""
    P, Fc, UV, _, _ = mesh.render_arrays()
    u0, v0, u1, v1 = box
    inside = (UV[:, 0] >= u0) & (UV[:, 0] <= u1) & (UV[:, 1] >= v0) & (UV[:, 1] <= v1)
    keep = inside[Fc].all(1)
    if not keep.any():
        raise InputError(f"no mesh face lies inside the geometry map's UV box {tuple(box)}")
    used = np.unique(Fc[keep])
    remap = np.full(len(P), -1, np.int64)
    remap[used] = np.arange(len(used))
    return P[used], remap[Fc[keep]].astype(np.int32), UV[used]


def vertices_from_geometry_map(gmap: np.ndarray, uv: np.ndarray, box) -> np.ndarray:
    """Geometry map float (G, G, 3) (row 0 at v = v1) sampled bilinearly at vertex UVs (M, 2)
    (OBJ convention) inside ``box``; texel centres at (k + 0.5) / G, clamped at the border
    (``grid_sample(align_corners=False, padding_mode="border")``). Returns float32 (M, 3)."""
    G = np.asarray(gmap, np.float64)
    n = G.shape[0]
    u0, v0, u1, v1 = box
    x = np.clip((uv[:, 0] - u0) / (u1 - u0) * n - 0.5, 0, n - 1)
    y = np.clip((v1 - uv[:, 1]) / (v1 - v0) * n - 0.5, 0, n - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, n - 1), np.minimum(y0 + 1, n - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = G[y0, x0] * (1 - fx) + G[y0, x1] * fx
    bot = G[y1, x0] * (1 - fx) + G[y1, x1] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


@dataclass(frozen=True)
class Template:
    """The asset's mesh topology inside the geometry map's UV box (from :func:`template_of`).

    Fields: faces int32 (F, 3); uv float32 (M, 2) OBJ convention; box (u0, v0, u1, v1)."""

    faces: np.ndarray
    uv: np.ndarray
    box: tuple[float, float, float, float]


def template_of(mesh: Mesh, box) -> Template:
    """The :class:`Template` of a template mesh and a geometry map's UV box."""
    _, F, UV = faces_in_box(mesh, box)
    return Template(F, UV.astype(np.float32), tuple(float(b) for b in box))


def asset_content(template: Template, gmap: np.ndarray, maps: PBRMaps, pose=None, name: str = "skin") -> SceneContent:
    """One asset frame as a :class:`SceneContent`: the geometry map (G, G, 3) head-frame metres
    sampled at the template's vertices, posed by ``pose`` = (R (3, 3), t (3,)) (``X_world = R X + t``;
    None = identity), smooth vertex normals, and ``maps`` as the capture's skin material."""
    X = vertices_from_geometry_map(gmap, template.uv, template.box).astype(np.float64)
    if pose is not None:
        R, t = (np.asarray(a, np.float64) for a in pose)
        X = X @ R.T + t
    if not np.isfinite(X).all():
        raise InputError("asset geometry holds NaN/Inf")
    X = X.astype(np.float32)
    mat = part_materials(maps, ("skin",))["skin"]
    return SceneContent((ShapeSpec(name, mat, X, template.faces, template.uv, vertex_normals(X, template.faces)),))


# ---------------------------------------------------------------------------------------------
# the render
def scene_dict(content: SceneContent, camera, light, *, dome=None, spp: int = 64, seed: int = 0,
               integrator: dict | None = None) -> dict:
    """The Mitsuba scene dict of one render (load with ``optimize=False`` to address parameters).
    ``light``: a :class:`LightSpec` or a sequence of them lit together (:func:`lighting_entries`).
    Default integrator: ``direct`` with hidden emitters."""
    d = {"type": "scene", "integrator": integrator or {"type": "direct", "hide_emitters": True},
         "sensor": sensor_entry(camera, spp, seed)}
    d.update(shape_entries(content))
    d.update(lighting_entries(light, dome))
    return d


def texture_keys(name: str = "skin", has_normal: bool = True) -> dict[str, str]:
    """``mi.traverse`` keys of a shape's PBR textures (the BSDF of ``capture.materials.bsdf_dict``)."""
    b = f"{name}.bsdf." + ("nested_bsdf." if has_normal else "")
    keys = {"albedo": b + "diffuse_reflectance.data", "specular": b + "specular_reflectance.data",
            "roughness": b + "alpha.data"}
    if has_normal:
        keys["normal"] = f"{name}.bsdf.normalmap.data"
    return keys


def set_crop_camera(params, cam: Camera, size: tuple[int, int]) -> None:
    """Move a loaded scene's sensor to camera ``cam`` (image size ``size`` = (H, W) unchanged)."""
    if (cam.height, cam.width) != tuple(size):
        raise ValueError(f"camera is {cam.width}x{cam.height}, the scene was built for {size[1]}x{size[0]}")
    d = sensor_entry(cam, 1)
    params["sensor.to_world"] = d["to_world"]
    params["sensor.x_fov"] = float(np.degrees(2 * np.arctan(0.5 * cam.width / cam.K[0, 0])))
    params.update()


class SceneRenderer:
    """One loaded scene (one lighting), re-rendered for new content of the same topology and for
    other crop cameras of the same size without reloading (scene parameters are updated in place).

    Args: as :func:`scene_dict`; needs an RGB Mitsuba variant.
    """

    def __init__(self, content: SceneContent, camera, light: LightSpec, *, dome=None, spp: int = 64,
                 integrator: dict | None = None):
        import mitsuba as mi

        v = mi.variant()
        if v is None or not v.endswith("_rgb"):
            raise RuntimeError(f"the asset renderer needs an RGB variant (diffcap.core.mitsuba_env.init('rgb')), not {v}")
        self.mi, self.spp, self.content = mi, spp, content
        self.size = (camera.height, camera.width)
        self.scene = mi.load_dict(scene_dict(content, camera, light, dome=dome, spp=spp, integrator=integrator),
                                  optimize=False)
        self.params = mi.traverse(self.scene)

    def set_content(self, content: SceneContent) -> None:
        """New positions, normals and texture arrays for the same shapes (same names, faces, texture sizes)."""
        from ..capture.content import update_positions

        if not self.content.same_topology(content) and [s.name for s in content.shapes] != list(self.content.names()):
            raise ValueError("set_content: other shapes than the scene was built with")
        update_positions(self.params, content)
        for s in content.shapes:
            m = s.material
            for k, key in texture_keys(s.name, m.normal is not None).items():
                a = {"albedo": m.albedo, "specular": m.specular, "roughness": m.roughness,
                     "normal": None if m.normal is None else np.clip((np.asarray(m.normal) + 1) * 0.5, 0, 1)}[k]
                if key in self.params and np.ndim(a) >= 2:
                    a = np.asarray(a, np.float32)
                    self.params[key] = self.mi.TensorXf(np.ascontiguousarray(a if a.ndim == 3 else a[..., None]))
        self.params.update()
        self.content = content

    def set_camera(self, camera: Camera) -> None:
        set_crop_camera(self.params, camera, self.size)

    def render(self, seed: int = 0) -> Render:
        img = np.array(self.mi.render(self.scene, spp=self.spp, seed=seed), np.float32)
        return Render(np.ascontiguousarray(img[..., :3]), np.ascontiguousarray(img[..., 3]))


def render(content: SceneContent, camera, light: LightSpec, *, dome=None, spp: int = 64, seed: int = 0) -> Render:
    """Render ``content`` seen by ``camera`` under ``light`` (needs an RGB Mitsuba variant)."""
    return SceneRenderer(content, camera, light, dome=dome, spp=spp).render(seed)
