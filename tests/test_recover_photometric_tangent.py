"""Tangent-space bake in Mitsuba's normalmap convention: re-rendering with the baked map
reproduces the intended object-space normals (Mitsuba's own shading-normal AOV)."""
from __future__ import annotations

import numpy as np

from diffcap.performer.raster import dilate
from diffcap.recover.photometric import normals as nrm
from diffcap.testing import scenes
from diffcap.recover.photometric import tangent as tan
from diffcap.recover.photometric import uvmerge as um


def test_bake_unbake_roundtrip():
    rng = np.random.default_rng(0)
    n_s = nrm.normalize(rng.normal(size=(500, 3)))
    dpdu = rng.normal(size=(500, 3))
    n_obj = nrm.normalize(n_s + 0.4 * rng.normal(size=(500, 3)))
    n_obj = np.where((np.einsum("mi,mi->m", n_obj, n_s) > 0.05)[:, None], n_obj, n_s)
    back = tan.unbake(tan.bake(n_obj, n_s, dpdu), n_s, dpdu)
    assert nrm.angle_deg(back, n_obj).max() < 0.05  # float32 arccos resolution


def test_rerender_with_baked_map_reproduces_normals(mi_rgb):
    from diffcap.stage import load_dome

    dome = load_dome("fastage")
    cam = dome.cameras_of("high_speed")[0].scaled(1 / 16)
    mesh = scenes.uv_sphere(0.1, 48, 96)
    S = 512
    lay = um.texel_layout(mesh, S)
    surf = um.texel_surface(mesh, lay)
    P = surf.position / 0.1
    # a smooth, strong object-space perturbation (up to ~17 deg)
    pert = np.stack([np.sin(9 * P[:, 1]), np.cos(7 * P[:, 0]), np.sin(5 * P[:, 0] + 3 * P[:, 1])], -1) * 0.3
    n_obj = nrm.normalize(surf.normal + pert)
    nt = tan.bake(n_obj, surf.normal, surf.dpdu)
    img = np.zeros((S * S, 3), np.float32)
    img[lay.index] = nt
    m = np.zeros(S * S, bool)
    m[lay.index] = True
    img, _ = dilate(img.reshape(S, S, 3), m.reshape(S, S), 3)
    # the same object normals as a UV image, for the per-pixel reference
    ref = np.zeros((S * S, 3), np.float32)
    ref[lay.index] = n_obj
    ref, _ = dilate(ref.reshape(S, S, 3), m.reshape(S, S), 3)
    rgb = np.clip((img + 1) * 0.5, 0, 1).astype(np.float32)
    bsdf = {"type": "normalmap", "normalmap": {"type": "bitmap", "bitmap": mi_rgb.Bitmap(rgb), "raw": True,
                                                "filter_type": "bilinear"},
            "bsdf": {"type": "diffuse"}}
    b = scenes.aov_buffers(cam, {"obj": scenes.mitsuba_mesh(mesh, "obj", bsdf)})
    mask = b["mask"] > 0.5
    uv = b["uv"][mask]
    from diffcap.performer.raster import uv_to_pixel
    import cv2

    xy = uv_to_pixel(uv.astype(np.float64), S, S).astype(np.float32)
    want = nrm.normalize(cv2.remap(ref, xy[:, 0:1], xy[:, 1:2], cv2.INTER_LINEAR).reshape(-1, 3))
    # compare where the perturbed normal faces the camera (Mitsuba flips normals seen from behind)
    facing = np.einsum("mi,mi->m", want, -cam.pixel_rays()[mask]) > 0.2
    err = nrm.angle_deg(b["normal"][mask], want)[facing]
    # the map tilts normals by ~10 deg on average; the re-render matches within texture filtering
    tilt = nrm.angle_deg(want, nrm.normalize(b["position"][mask]))[facing]
    assert tilt.mean() > 5.0
    assert err.mean() < 0.2 and np.percentile(err, 99) < 1.0
