"""doctor's libLLVM check: >= 16 accepted, 14/15 rejected with a one-line fix."""
from __future__ import annotations

import pytest

from diffcap.core import doctor, mitsuba_env
from diffcap.core.errors import EnvironmentProblem


def _fake(monkeypatch, majors):
    monkeypatch.setattr(mitsuba_env, "find_libllvm",
                        lambda: [mitsuba_env.LLVMInfo(f"/usr/lib/libLLVM-{m}.so", m) for m in majors])
    monkeypatch.setattr(mitsuba_env, "has_cuda", lambda: False)
    monkeypatch.setenv("DIFFCAP_DOCTOR_NO_RENDER", "1")


@pytest.mark.parametrize("majors", [[15, 14], [14], []])
def test_old_or_missing_llvm_is_rejected(monkeypatch, capsys, majors):
    _fake(monkeypatch, majors)
    with pytest.raises(EnvironmentProblem, match="libLLVM >= 16 not found"):
        mitsuba_env.check_llvm()
    from diffcap.cli import main

    assert main(["doctor"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "apt-get install -y libllvm19" in err[0]


def test_new_llvm_is_chosen_first(monkeypatch):
    _fake(monkeypatch, [15, 19, 14, 17])
    assert mitsuba_env.check_llvm().major == 19
    rep = doctor.report()
    assert rep["ok"] and rep["libllvm"]["major"] == 19
    assert rep["variant"] == "llvm_ad_rgb" and rep["polarized_variant"] == "llvm_ad_spectral_polarized"


def test_version_parsing():
    assert mitsuba_env._major("/usr/lib/x86_64-linux-gnu/libLLVM-19.so.1") == 19
    assert mitsuba_env._major("/usr/lib/llvm-16/lib/libLLVM.so.1") == 16
    assert mitsuba_env._major("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1") == 19
