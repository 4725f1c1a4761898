"""The rendered capture: what the FaStage's cameras record, polarized, with ground truth.

- :mod:`.materials`: pplastic-style skin/eyes/teeth/gums materials from PBR maps.
- :mod:`.content`: shapes + materials as arrays (sphere, mesh, a performer at any time).
- :mod:`.fast`: the fast analytic renderer (``FastRenderer``, ``render_subframes``, ``render_gt``).
- :mod:`.reference`: the reference renderer (polarizer sheets, stokes + volpath, polarized variant).
- :mod:`.camera_model`: exposure, shot/read noise, quantization.
- :mod:`.dataset`: the dataset on disk (docs/CAPTURE_LAYOUT.md): writer, resume, check; :mod:`.cli`.
- :mod:`.layout`: its reader for recovery (``CaptureFolder``: the recorded ``rgb`` images,
  calibration, schedule, dome; nothing a renderer alone knows).
- :mod:`.truth`: its reader for validation (``CaptureTruth``: gt/, truth layers, the performer run).
"""
