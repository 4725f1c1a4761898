"""Stage 4, the capture math of Sec. 4: from what the cameras recorded to per-frame assets.

- :mod:`.photometric`: polarized spherical-gradient subframes -> PBR maps (separation, normals,
  albedo/specular, optional flow alignment, UV merge across the high-speed views, tangent bake).
- :mod:`.geometry`: machine-vision views -> MVS point clouds -> template fit -> head pose -> geometry maps.
- :mod:`.stabilize`: the texture-stabilization U-Net Phi over a recovered sequence.

Validation against rendered truth is not here: it lives in :mod:`diffcap.validation`.
"""
