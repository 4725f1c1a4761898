"""``import diffcap`` caps PyTorch's CPU kernels at AVX2 on x86-64 (diffcap/core/numerics.py).

Each case runs a fresh interpreter, since each library reads its variable once, at its first kernel.
"""
import json
import os
import platform
import subprocess
import sys

import pytest

from diffcap.core import numerics
from diffcap.core.numerics import CAPS

X86 = platform.machine().lower() in ("x86_64", "amd64") and numerics.has_avx2()
PROBE = ("import json, diffcap, torch; from diffcap.core import numerics; torch.ones(3).sum(); "
         "print(json.dumps(numerics.describe()))")


def _probe(**env):
    clean = {k: v for k, v in os.environ.items() if k not in CAPS and k != "DIFFCAP_NATIVE_ISA"}
    out = subprocess.run([sys.executable, "-c", PROBE], env=clean | env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not X86, reason="the cap applies to x86-64 CPUs with AVX2 only")
def test_import_caps_torch_kernels_at_avx2():
    d = _probe()
    assert {k: d[k] for k in CAPS} == CAPS
    assert d["torch_cpu_capability"] == "AVX2"  # on an AVX-512 machine torch alone reports AVX512


@pytest.mark.skipif(not X86, reason="the cap applies to x86-64 CPUs with AVX2 only")
def test_a_users_setting_and_the_opt_out_are_kept():
    d = _probe(ATEN_CPU_CAPABILITY="default")
    assert d["ATEN_CPU_CAPABILITY"] == "default" and d["torch_cpu_capability"] == "DEFAULT"
    assert d["ONEDNN_MAX_CPU_ISA"] == "AVX2"
    d = _probe(DIFFCAP_NATIVE_ISA="1")
    assert all(d[k] is None for k in CAPS)


def test_no_cap_off_x86_or_without_avx2(tmp_path, monkeypatch):
    for k in CAPS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.delenv("DIFFCAP_NATIVE_ISA", raising=False)
    avx2 = tmp_path / "avx2"
    avx2.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx fma avx2 bmi2\n")
    old = tmp_path / "old"
    old.write_text("processor\t: 0\nflags\t\t: fpu sse2 sse4_2 avx\n")
    assert numerics.has_avx2(str(avx2)) and not numerics.has_avx2(str(old))
    assert not numerics.has_avx2(str(tmp_path / "missing"))
    numerics.pin_cpu_isa("aarch64", str(avx2))
    numerics.pin_cpu_isa("x86_64", str(old))  # ATen would take avx2 on this CPU and crash
    assert all(k not in os.environ for k in CAPS)
    numerics.pin_cpu_isa("x86_64", str(avx2))
    assert {k: os.environ[k] for k in CAPS} == CAPS
