"""Surface materials of the captured performer, shared by the fast and the reference renderer.

Every part is a dielectric-coated diffuse surface (Mitsuba's ``pplastic`` model): a GGX
microfacet coat of index ``ior`` whose reflection carries the full Fresnel Mueller matrix, over a
Lambertian base of albedo ``rho_d`` that depolarizes the light it scatters, with Fresnel
transmission in and out. ``rho_s`` scales the coat's lobe (docs/NOTATION.md: 1.0 = a dielectric
of IOR ``ior``). Parts differ by constants (eyes: smooth cornea; teeth: enamel; gums; mouth).

Textures follow the UV image convention of docs/NOTATION.md (row 0 is v = 1); meshes handed to
Mitsuba carry (u, 1 - v), so the arrays go to Mitsuba as they are. Tangent-space normal maps are
OpenGL (Y+) as Mitsuba's ``normalmap`` reads them.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..core.structures import PBRMaps

SKIN_IOR = 1.4
"""index of refraction of the skin's oily/epidermal layer (NOTATION: rho_s = 1 means this IOR)"""


@dataclass(frozen=True)
class SurfaceMaterial:
    """One part's material.

    Fields:
        albedo: float32 (H, W, 3) linear RGB texture, or an RGB triple: diffuse albedo rho_d.
        specular: float32 (H, W) texture or a number: rho_s, scale of the Fresnel-weighted lobe.
        roughness: float32 (H, W) texture or a number: GGX alpha.
        normal: float32 (H, W, 3) unit tangent-space normals in [-1, 1] (OpenGL Y+), or None.
        ior: index of refraction of the coat (the outside is air, IOR 1).
    """

    albedo: np.ndarray | tuple[float, float, float]
    specular: np.ndarray | float = 1.0
    roughness: np.ndarray | float = 0.3
    normal: np.ndarray | None = None
    ior: float = SKIN_IOR

    def __post_init__(self):
        if self.ior <= 1.0:
            raise ValueError(f"SurfaceMaterial.ior must exceed 1 (air), got {self.ior}")
        a = np.asarray(self.albedo)
        if not (a.shape == (3,) or (a.ndim == 3 and a.shape[2] == 3)):
            raise ValueError(f"SurfaceMaterial.albedo must be an RGB triple or (H, W, 3), got {a.shape}")
        for name in ("specular", "roughness"):
            v = np.asarray(getattr(self, name))
            if not (v.ndim == 0 or v.ndim == 2):
                raise ValueError(f"SurfaceMaterial.{name} must be a number or (H, W), got {v.shape}")
        r = np.asarray(self.roughness)
        if not np.all(r > 0):
            raise ValueError("SurfaceMaterial.roughness (GGX alpha) must be > 0")
        if self.normal is not None and (np.ndim(self.normal) != 3 or np.shape(self.normal)[2] != 3):
            raise ValueError(f"SurfaceMaterial.normal must be (H, W, 3), got {np.shape(self.normal)}")


#: Per-part constants replacing the skin maps' specular and roughness (the albedo map is kept).
PART_CONSTANTS = {
    "eyes": {"specular": 1.0, "roughness": 0.03, "ior": 1.376},   # cornea
    "teeth": {"specular": 1.0, "roughness": 0.15, "ior": 1.62},   # enamel
    "gums": {"specular": 1.0, "roughness": 0.25, "ior": 1.4},     # wet mucosa
    "mouth": {"specular": 0.5, "roughness": 0.40, "ior": 1.4},    # mouth socket, tongue
}


def part_materials(maps: PBRMaps, parts=("skin", "eyes", "teeth", "gums", "mouth")) -> dict[str, SurfaceMaterial]:
    """Materials for the performer's render parts from its PBR maps (one UV atlas for all parts).

    ``skin`` uses every map; the other parts keep the albedo map and take the constants of
    :data:`PART_CONSTANTS` (no normal map).
    """
    skin = SurfaceMaterial(albedo=np.asarray(maps.albedo, np.float32), specular=np.asarray(maps.specular, np.float32),
                           roughness=np.maximum(np.asarray(maps.roughness, np.float32), 1e-3),
                           normal=np.asarray(maps.normal, np.float32), ior=SKIN_IOR)
    out = {}
    for p in parts:
        if p == "skin":
            out[p] = skin
        else:
            c = PART_CONSTANTS.get(p, PART_CONSTANTS["mouth"])
            out[p] = replace(skin, normal=None, **c)
    return out


def _bitmap(arr: np.ndarray, raw: bool) -> dict:
    import mitsuba as mi

    a = np.ascontiguousarray(np.asarray(arr, np.float32))
    if a.ndim == 2:
        a = a[..., None]
    return {"type": "bitmap", "bitmap": mi.Bitmap(a), "raw": raw, "filter_type": "bilinear", "wrap_mode": "clamp"}


def texture_dict(value, *, raw: bool = True) -> dict | float:
    """A Mitsuba texture dict for an array (bitmap) or a constant (``rgb``/float).

    ``raw=False`` lets spectral variants upsample an RGB reflectance (the albedo); scalar maps
    and normal maps are raw data.
    """
    v = np.asarray(value)
    if v.ndim == 0:
        return float(v)
    if v.shape == (3,):
        return {"type": "rgb", "value": [float(x) for x in v]}
    return _bitmap(v, raw)


def bsdf_dict(mat: SurfaceMaterial, normalmap_plugin: str = "normalmap") -> dict:
    """The Mitsuba BSDF of a material: ``pplastic`` (GGX), inside a normal-map adapter when it has one.

    ``normalmap_plugin="diffcap_normalmap"`` uses diffcap.capture.polarized_normalmap (correct
    Stokes frames in polarized variants; register it first).
    """
    alpha = texture_dict(mat.roughness)
    spec = texture_dict(mat.specular)
    pp = {"type": "pplastic", "distribution": "ggx", "int_ior": float(mat.ior), "ext_ior": 1.0,
          "diffuse_reflectance": texture_dict(mat.albedo, raw=False), "alpha": alpha,
          "specular_reflectance": spec}
    if mat.normal is None:
        return pp
    rgb = np.clip((np.asarray(mat.normal, np.float32) + 1.0) * 0.5, 0.0, 1.0)
    key = "nested" if normalmap_plugin == "diffcap_normalmap" else "bsdf"
    return {"type": normalmap_plugin, "normalmap": _bitmap(rgb, raw=True), key: pp}
