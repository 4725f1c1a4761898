"""The synthetic performer: ICT faces (or a built-in head), performances over time, and
ground-truth physically-based textures. See docs/PERFORMER_LAYOUT.md for the run folder."""
