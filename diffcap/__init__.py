"""diffcap: a simulated FaStage light stage and the capture / neural-asset pipeline of
Zhang et al. 2022, "Video-driven Neural Physically-based Facial Asset for Production".

Subpackages follow the data flow (each imports only ``core`` and earlier stages):

``core``  shared I/O, config, run folders, Mitsuba set-up, typed structures
``stage``  the FaStage dome as data (lights, polarizers, cameras, schedule, scene dicts)
``performer``  synthetic ICT faces, performances, ground-truth PBR textures
``capture``  rendered captures (fast and reference renderers) written as datasets
``recover``  capture math (photometric, geometry, stabilization) and validation
``asset``  the neural facial asset (VAEs, mapping MLP, training)

Notation is fixed in ``docs/NOTATION.md``.
"""

__version__ = "0.1.0"

from .core.numerics import pin_cpu_isa as _pin_cpu_isa

_pin_cpu_isa()  # before any torch kernel is chosen: the same kernel ISA on AVX2 and AVX-512 machines
