"""Texture stabilization (Sec. 4.2, Eqs. 1-5): the U-Net Phi (:mod:`.model`) and its run over a
recovered sequence (:mod:`.run`)."""
