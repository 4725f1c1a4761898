"""Mitsuba / Dr.Jit set-up: the libLLVM check and the one place a variant is chosen.

Mitsuba's LLVM backend needs libLLVM >= 16 (LLVM 15 aborts in instruction selection, LLVM 14
leaves the backend inactive). :func:`find_libllvm` looks for the newest library, and
:func:`init` points ``DRJIT_LIBLLVM_PATH`` at it *before* drjit is imported, then sets the
variant. Call :func:`init` once at an entry point (CLI command, test fixture, script); library
code imports ``mitsuba`` lazily and never sets a variant itself, with one exception: the asset
``Trainer`` with its render loss on sets the RGB variant of its torch device's backend, which the
Dr.Jit bridge to torch needs.

Variants (``kind``):
``rgb``        ``cuda_ad_rgb`` where a CUDA device is present, else ``llvm_ad_rgb``
``polarized``  ``cuda_ad_spectral_polarized`` / ``llvm_ad_spectral_polarized`` (the pip wheel has no
               rgb_polarized variant; docs/MITSUBA_FINDINGS.md)
``mono_polarized``  ``*_ad_mono_polarized``
"""
from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import subprocess
from dataclasses import dataclass

from .errors import EnvironmentProblem

MIN_LLVM = 16
_SEARCH = [
    "/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib", "/usr/lib64",
    "/usr/local/lib", "/opt/homebrew/opt/llvm/lib",
]
FIX = "install libLLVM >= 16: `apt-get update && apt-get install -y libllvm19` (or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= 16)"


@dataclass(frozen=True)
class LLVMInfo:
    """A libLLVM found on this machine: its path and major version (None if unparseable)."""

    path: str
    major: int | None


def _major(path: str) -> int | None:
    """LLVM major version from a library path (libLLVM-19.so, llvm-16/lib/libLLVM.so.1, libLLVM.so.19.1)."""
    base = os.path.basename(path)
    for pat, text in ((r"LLVM-(\d+)", base), (r"llvm-(\d+)", path), (r"LLVM\.so\.(\d{2,})", base)):
        m = re.search(pat, text)
        if m:
            return int(m.group(1))
    return None


def find_libllvm() -> list[LLVMInfo]:
    """All libLLVM shared libraries found, newest first (``DRJIT_LIBLLVM_PATH`` first if set)."""
    found: dict[str, LLVMInfo] = {}
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env and os.path.exists(env):
        found[os.path.realpath(env)] = LLVMInfo(env, _major(os.path.realpath(env)) or _major(env))
    pats = ["libLLVM-*.so*", "libLLVM.so.*", "libLLVM.so", "libLLVM*.dylib", "llvm-*/lib/libLLVM*.so*"]
    for d in _SEARCH:
        for pat in pats:
            for p in glob.glob(os.path.join(d, pat)):
                rp = os.path.realpath(p)
                if rp not in found:
                    found[rp] = LLVMInfo(p, _major(rp) or _major(p))
    lst = list(found.values())
    env_first = [i for i in lst if env and i.path == env]
    rest = sorted((i for i in lst if i not in env_first), key=lambda i: -(i.major or 0))
    return env_first + rest


def check_llvm() -> LLVMInfo:
    """The libLLVM drjit should use; raises EnvironmentProblem (with the fix) if none >= 16."""
    libs = find_libllvm()
    good = [i for i in libs if (i.major or 0) >= MIN_LLVM]
    if not good:
        have = ", ".join(f"{os.path.basename(i.path)} ({i.major})" for i in libs) or "none"
        raise EnvironmentProblem(f"libLLVM >= {MIN_LLVM} not found (found: {have}); LLVM 14/15 crash inside Mitsuba; {FIX}")
    return good[0]


def has_cuda() -> bool:
    """True if an NVIDIA driver answers (``nvidia-smi -L`` lists a GPU)."""
    exe = shutil.which("nvidia-smi")
    if not exe:
        return False
    try:
        out = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return out.returncode == 0 and "GPU" in out.stdout


def variant_name(kind: str = "rgb", backend: str | None = None) -> str:
    """Variant for ``kind`` on ``backend`` (``cuda``/``llvm``; default: cuda if present)."""
    kinds = {"rgb": "ad_rgb", "polarized": "ad_spectral_polarized", "mono_polarized": "ad_mono_polarized",
             "mono": "ad_mono", "spectral": "ad_spectral"}
    if kind not in kinds:
        raise ValueError(f"unknown variant kind {kind!r} (one of {', '.join(kinds)})")
    if backend is None:
        backend = os.environ.get("DIFFCAP_BACKEND") or ("cuda" if has_cuda() else "llvm")
    return f"{backend}_{kinds[kind]}"


def init(kind: str = "rgb", backend: str | None = None, threads: int | None = None):
    """Check LLVM (for the llvm backend), set the Mitsuba variant, return the ``mitsuba`` module.

    Safe to call again with another kind: Mitsuba switches variants; objects built under the
    previous variant must not be mixed with the new one.
    """
    name = variant_name(kind, backend)
    if name.startswith("llvm"):
        info = check_llvm()
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", os.path.realpath(info.path))
    import mitsuba as mi

    if mi.variant() != name:
        if name not in mi.variants():
            raise EnvironmentProblem(f"Mitsuba variant {name} not available (have: {', '.join(mi.variants())})")
        mi.set_variant(name)
    mi.set_log_level(mi.LogLevel.Error)
    if threads is not None:
        import drjit as dr

        dr.set_thread_count(threads)
    return mi


@contextlib.contextmanager
def drjit_threads(n: int | None):
    """Run the block with Dr.Jit on ``n`` worker threads (``None`` or 0: leave its count), and give
    Dr.Jit its count back after. Call after :func:`init` (which sets the LLVM path drjit reads)."""
    if not n:
        yield
        return
    import drjit as dr

    before = dr.thread_count()
    dr.set_thread_count(n)
    try:
        yield
    finally:
        dr.set_thread_count(before)
