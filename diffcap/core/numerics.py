"""One vector instruction set for PyTorch's CPU kernels, so a training run gives the same numbers on
AVX2 and AVX-512 machines.

PyTorch picks its CPU kernels by the machine's widest vector ISA (ATen's dispatch, oneDNN's
convolutions, MKL's BLAS). AVX-512 and AVX2 kernels sum in other orders and round differently,
and a training run, which is chaotic in its weights, then diverges: the same code, set and seed
selected another checkpoint on an AVX-512 machine than on an AVX2 one (train/README.md, section
"One vector ISA on every x86 machine"). :func:`pin_cpu_isa`, run when ``diffcap`` is imported, sets
the three libraries' documented caps to AVX2 on x86-64 before any kernel is chosen (each library
reads its variable once, at its first kernel). A variable the user set is left as it is;
``DIFFCAP_NATIVE_ISA=1`` keeps every library's own choice. Mitsuba's Dr.Jit kernels are not
covered: Dr.Jit compiles for the host CPU.
"""
from __future__ import annotations

import os
import platform
import sys

CAPS = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
        "MKL_CBWR": "AVX2"}
"""The variables set (ATen's kernel dispatch, oneDNN, MKL's code path and its conditional numerical
reproducibility mode) and their AVX2 values."""


def pin_cpu_isa() -> None:
    """Cap PyTorch's CPU kernels at AVX2 on x86-64 (no-op elsewhere, for set variables, or with
    ``DIFFCAP_NATIVE_ISA=1``)."""
    if os.environ.get("DIFFCAP_NATIVE_ISA") == "1" or platform.machine().lower() not in ("x86_64", "amd64"):
        return
    for k, v in CAPS.items():
        os.environ.setdefault(k, v)


def describe() -> dict:
    """What a run folder's manifest records: the variables and, once torch is loaded, the ISA its
    kernels dispatch to."""
    d = {k: os.environ.get(k) for k in CAPS}
    if "torch" in sys.modules:
        d["torch_cpu_capability"] = sys.modules["torch"].backends.cpu.get_cpu_capability()
    return d
