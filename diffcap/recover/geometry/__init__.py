"""Geometry recovery (Sec. 4.2): multi-view stereo (:mod:`.mvs`), template fit (:mod:`.fit`), head
pose (:mod:`.pose`), the per-frame pipeline (:mod:`.pipeline`) and its run folder (:mod:`.run`)."""
