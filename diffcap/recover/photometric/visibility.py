"""Which of the dome's LEDs a surface point sees, from the frame's geometry (self-shadowing).

The dome tables of :mod:`normals` and the LED sums of :mod:`specular` assume that every LED above
a point's tangent plane lights it. On a face that fails around the nose, the eye sockets, the
lips and under the jaw: on the ICT head at demo size about 40 % of the skin pixels lose more
than 0.1 % of their irradiance to occluders, and those pixels carried most of the diffuse-normal
error (docs/RECOVERY_ACCURACY.md). Recovery knows the geometry (recovered, or the truth
in validation), so it casts one shadow ray per point and LED against that mesh and inverts the
response of the LEDs the point actually sees.

Rays run through Mitsuba's ``ray_test`` on the mesh (the variant is set by the entry point,
``diffcap.core.mitsuba_env.init("rgb")``), from the point offset by ``offset`` metres along its
normal to the LED. Arrays: M points, L LEDs; float32, world frame, metres.
"""
from __future__ import annotations

import numpy as np

from ...core.errors import EnvironmentProblem
from ...core.structures import Mesh

RAYS_PER_BATCH = 1 << 21
"""shadow rays traced per Mitsuba call (memory: ~40 bytes a ray)"""


class Occluder:
    """A frame's mesh as a Mitsuba scene for shadow rays.

    Args:
        mesh: the frame's geometry (world frame, metres); every face occludes.
    """

    def __init__(self, mesh: Mesh):
        try:
            import drjit as dr
            import mitsuba as mi
        except ImportError as exc:  # pragma: no cover - mitsuba is a dependency
            raise EnvironmentProblem(f"LED visibility needs Mitsuba ({exc})") from None
        if mi.variant() is None:
            raise EnvironmentProblem("LED visibility: no Mitsuba variant is set (call "
                                     "diffcap.core.mitsuba_env.init('rgb') at the entry point)")
        P = np.ascontiguousarray(mesh.positions, np.float32)
        F = np.ascontiguousarray(mesh.faces, np.uint32)
        m = mi.Mesh("occluder", vertex_count=len(P), face_count=len(F))
        p = mi.traverse(m)
        p["vertex_positions"] = dr.ravel(mi.Point3f(P.T))
        p["faces"] = dr.ravel(mi.Vector3u(F.T))
        p.update()
        self._mi, self._dr = mi, dr
        self._scene = mi.load_dict({"type": "scene", "occluder": m})

    def visible(self, points: np.ndarray, normals: np.ndarray, leds: np.ndarray, offset: float = 1e-4) -> np.ndarray:
        """bool (M, L): whether the segment from each point (offset along its normal) to each LED is free.

        Args:
            points: float32 (M, 3) surface points; normals: float32 (M, 3) their unit normals
                (outward, the side the LEDs light); leds: float32 (L, 3) LED positions.
        """
        mi, dr = self._mi, self._dr
        P = np.asarray(points, np.float32)
        o = P + np.float32(offset) * np.asarray(normals, np.float32)
        Lp = np.asarray(leds, np.float32)
        M, L = len(P), len(Lp)
        out = np.zeros((M, L), bool)
        if M == 0 or L == 0:
            return out
        leds_dr = mi.Point3f(np.ascontiguousarray(Lp.T))
        step = max(1, RAYS_PER_BATCH // L)
        for a in range(0, M, step):
            b = min(M, a + step)
            # ray i of the batch: point a + i // L toward LED i % L (built by gathers, no (m L, 3) host arrays)
            orig_dr = mi.Point3f(np.ascontiguousarray(o[a:b].T))
            i = dr.arange(mi.UInt32, (b - a) * L)
            m = i // L
            org = dr.gather(mi.Point3f, orig_dr, m)
            d = dr.gather(mi.Point3f, leds_dr, i - m * L) - org
            dist = dr.norm(d)
            ray = mi.Ray3f(org, d / dr.maximum(dist, 1e-12))
            ray.maxt = dist * 0.9999
            out[a:b] = ~np.asarray(self._scene.ray_test(ray), bool).reshape(b - a, L)
        return out


def led_visibility(occluder: Occluder | None, leds: tuple, points: np.ndarray, normals: np.ndarray):
    """(cross, parallel) float32 (M, L_group) LED visibility of the two groups' LEDs
    (:class:`diffcap.recover.photometric.specular.DomeLeds`), or None without an occluder."""
    if occluder is None:
        return None
    pos = np.concatenate([g.pos for g in leds])
    vis = occluder.visible(points, normals, pos).astype(np.float32)
    n0 = len(leds[0].pos)
    return np.ascontiguousarray(vis[:, :n0]), np.ascontiguousarray(vis[:, n0:])
