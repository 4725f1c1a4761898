"""Capture math: photometric recovery of PBR maps from polarized spherical-gradient subframes
(separation, normals, albedo, optional flow alignment, UV merge across the high-speed views,
tangent-space bake) and its validation against rendered truth; geometry recovery and texture
stabilization live beside it (``geometry_cli``)."""
