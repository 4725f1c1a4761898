"""One vector instruction set for PyTorch's CPU kernels on AVX2 and AVX-512 machines, so a training
run does not diverge by which of the two it runs on.

PyTorch picks its CPU kernels by the machine's widest vector ISA (ATen's dispatch, oneDNN's
convolutions, MKL's BLAS). AVX-512 and AVX2 kernels sum in other orders and round differently,
and a training run, which is chaotic in its weights, then diverges: the same code, set and seed
selected another checkpoint on an AVX-512 machine than on an AVX2 one (train/README.md, section
"One vector ISA on every x86 machine"). :func:`pin_cpu_isa`, run when ``diffcap`` is imported, sets
the three libraries' documented caps to AVX2 on x86-64 CPUs with AVX2 before any kernel is chosen
(each library reads its variable once, at its first kernel; importing torch first is fine as long
as no kernel ran). A variable the user set is left as it is;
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


def has_avx2(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """The CPU reports AVX2 and FMA (Linux's flags; False where they cannot be read)."""
    try:
        with open(cpuinfo, encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[-1].split())
                    return {"avx2", "fma"} <= flags
    except OSError:
        pass
    return False


def pin_cpu_isa(machine: str | None = None, cpuinfo: str = "/proc/cpuinfo") -> None:
    """Cap PyTorch's CPU kernels at AVX2 on an x86-64 CPU that has AVX2 and FMA (no-op elsewhere:
    ATen takes the cap without checking the CPU; for variables already set; with
    ``DIFFCAP_NATIVE_ISA=1``)."""
    machine = (machine or platform.machine()).lower()
    if os.environ.get("DIFFCAP_NATIVE_ISA") == "1" or machine not in ("x86_64", "amd64") or not has_avx2(cpuinfo):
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
