"""Validation of the capture math against the rendered truth: ``diffcap validate`` (:mod:`.validate`),
the explanatory sweeps (:mod:`.sweeps`) and the small renders they use (:mod:`.synthetic`).

This package reads ground truth (the performer run, the capture's truth layers) by design; nothing in
the recovery chain (recover, dataset, asset) imports it.
"""
