"""``diffcap doctor``: versions, the Mitsuba variants diffcap will use, and the libLLVM check."""
from __future__ import annotations

import json
import os
import sys

from . import mitsuba_env
from .errors import EnvironmentProblem
from .runfolder import package_versions


def report() -> dict:
    """Facts about this machine; ``ok`` is False (with ``problem``/``fix``) when libLLVM is unusable."""
    info: dict = {"python": sys.version.split()[0], "versions": package_versions()}
    libs = mitsuba_env.find_libllvm()
    info["libllvm_found"] = [{"path": i.path, "major": i.major} for i in libs]
    cuda = mitsuba_env.has_cuda()
    info["cuda"] = cuda
    info["variant"] = mitsuba_env.variant_name("rgb")
    info["polarized_variant"] = mitsuba_env.variant_name("polarized")
    try:
        chosen = mitsuba_env.check_llvm()
        info["libllvm"] = {"path": chosen.path, "major": chosen.major}
        info["ok"] = True
    except EnvironmentProblem as exc:
        info["libllvm"] = None
        info["ok"] = cuda  # the CUDA backend does not need LLVM
        info["problem"] = str(exc)
        info["fix"] = mitsuba_env.FIX
    # diffcap.recover runs its photometric kernels on Dr.Jit's LLVM backend when it is usable (merge.backend = auto)
    info["recovery_kernels"] = "drjit (LLVM)" if info["libllvm"] else "numpy (no libLLVM >= 16)"
    if info["ok"] and os.environ.get("DIFFCAP_DOCTOR_NO_RENDER") != "1":
        info["render_check"] = _render_check()
    return info


def _render_check() -> str:
    """Render one tiny image in the chosen rgb variant (catches an LLVM that loads but crashes)."""
    try:
        mi = mitsuba_env.init("rgb")
        import numpy as np

        img = np.array(mi.render(mi.load_dict(mi.cornell_box()), spp=1))
        return f"ok ({mi.variant()}, {img.shape[1]}x{img.shape[0]})"
    except Exception as exc:  # report, do not crash the doctor
        return f"failed: {exc}"


def run(args) -> int:
    info = report()
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        print(f"python            {info['python']}")
        for k, v in info["versions"].items():
            print(f"{k:<32}{v}")
        print(f"cuda              {'yes' if info['cuda'] else 'no'}")
        print(f"variant           {info['variant']}")
        print(f"polarized variant {info['polarized_variant']}")
        ll = info["libllvm"]
        print(f"libLLVM           {ll['path'] + ' (' + str(ll['major']) + ')' if ll else 'NOT USABLE'}")
        print(f"recovery kernels  {info['recovery_kernels']}")
        if "render_check" in info:
            print(f"render check      {info['render_check']}")
    if not info["ok"]:
        print(f"diffcap: error: {info['problem']}", file=sys.stderr)
        return 2
    return 0


def register(groups) -> None:
    p = groups["_top"].add_parser("doctor", help="check versions, Mitsuba variant and libLLVM")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)
