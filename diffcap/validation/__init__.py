"""Validation of the capture math against the rendered truth: ``diffcap validate`` (:mod:`.cli`):
photometric maps (:mod:`.validate`), geometry runs (:mod:`.geometry`), stabilized maps
(:mod:`.stabilize`), the explanatory sweeps (:mod:`.sweeps`) and the small renders they use
(:mod:`.synthetic`). The truth is read through :class:`diffcap.capture.truth.CaptureTruth`.

This package reads ground truth (the performer run, the capture's truth layers) by design; nothing in
the recovery chain (recover, dataset, asset) imports it.
"""
