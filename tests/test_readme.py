"""The README works as written: its "Running a stage by hand" block runs line by line (default
suite; the built-in head keeps it short), and its two set-up commands run from a fresh clone
(``slow``). The commands are parsed out of README.md, so an edit there is what gets tested."""
from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The data flow the by-hand block must show, in this order (first occurrences of its commands); the
# validations (which read the rendered truth) come after the recovery they measure.
CHAIN = ["synth performer", "synth capture", "recover geometry", "recover photometric", "recover stabilize",
         "dataset build", "train", "infer"]


def _bash_block(heading: str) -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    part = text.split(heading, 1)[1]
    m = re.search(r"```bash\n(.*?)```", part, re.S)
    assert m, f"README: no bash block after {heading!r}"
    return [ln for ln in m.group(1).splitlines() if ln.strip()]


def _commands(lines: list[str]) -> list[list[str]]:
    """Each ``diffcap ...`` command of the lines (``&&`` chains split, comments dropped)."""
    cmds = []
    for ln in lines:
        words = shlex.split(ln, comments=True)
        if not words or words[0] == "source":
            continue
        cur: list[str] = []
        for w in words + ["&&"]:
            if w == "&&":
                if cur:
                    assert cur[0] == "diffcap", f"README by-hand line runs {cur[0]!r}, not diffcap: {ln}"
                    cmds.append(cur[1:])
                cur = []
            else:
                cur.append(w)
    return cmds


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFCAP_NO_PROGRESS="1", OPENBLAS_NUM_THREADS="1")
    env["DIFFCAP_ICT_PATH"] = "builtin"  # what the README's comment says to do without ICT; fast
    return env


def test_readme_by_hand_sequence_runs_as_written(tmp_path):
    cmds = _commands(_bash_block("## Running a stage by hand"))
    names = [" ".join(c[:2]) if c[0] in ("synth", "recover", "dataset", "stage") else c[0] for c in cmds]
    first = [n for i, n in enumerate(names) if n in CHAIN and n not in names[:i]]
    assert first == CHAIN, f"README by-hand sequence runs {first}, the data flow is {CHAIN}"
    assert "validate" in names and names.index("validate") > names.index("recover photometric")
    photometric = cmds[names.index("recover photometric")]
    assert "--geometry" in photometric, "recover photometric must name the recovered geometry"
    for argv in cmds:
        r = subprocess.run([sys.executable, "-m", "diffcap", *argv], cwd=tmp_path, env=_env(),
                           capture_output=True, text=True)
        assert r.returncode == 0, f"diffcap {shlex.join(argv)}: exit {r.returncode}\n{r.stderr[-2000:]}"
        out = tmp_path / argv[argv.index("--out") + 1]
        man = json.loads((out / "manifest.json").read_text())
        assert man["status"] == "complete" and man["command"] == shlex.join(["diffcap", *argv])
    kinds = {json.loads(p.read_text())["kind"] for p in (tmp_path / "runs").glob("*/manifest.json")}
    assert kinds == {"stage", "performer", "capture", "geometry", "recovery", "stabilize", "validation", "dataset",
                     "training", "inference"}
    n = int(cmds[names.index("synth performer")][cmds[names.index("synth performer")].index("--frames") + 1][1:])
    perf_cfg = (tmp_path / "runs" / "perf" / "config.toml").read_text()
    assert f"\nframes = {n}\n" in perf_cfg  # the config records what was done (--frames :N)


@pytest.mark.slow
def test_readme_setup_commands_from_a_fresh_clone(tmp_path):
    """``bash scripts/bootstrap.sh demo`` and ``... test`` in a fresh clone of this checkout's HEAD."""
    lines = _bash_block("# diffcap")
    setup = [shlex.split(ln, comments=True) for ln in lines]
    assert [s[:2] for s in setup] == [["bash", "scripts/bootstrap.sh"]] * 2, setup
    clone = tmp_path / "diffcap"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["DIFFCAP_NO_PROGRESS"] = "1"
    for argv in setup:
        r = subprocess.run(argv, cwd=clone, env=env, capture_output=True, text=True)
        assert r.returncode == 0, f"{shlex.join(argv)}: exit {r.returncode}\n{r.stdout[-1500:]}\n{r.stderr[-1500:]}"
    man = json.loads((clone / "runs" / "demo" / "infer" / "manifest.json").read_text())
    assert man["status"] == "complete" and man["kind"] == "inference"
    # a second run installs nothing again and resumes the demo (every step done already)
    r = subprocess.run(setup[0], cwd=clone, env=env, capture_output=True, text=True)
    assert r.returncode == 0 and "installing" not in r.stdout + r.stderr
    assert r.stderr.count("done already") == 9, r.stderr[-1500:]


def _have_llvm(root: Path) -> int:
    env = {k: v for k, v in os.environ.items() if k != "DRJIT_LIBLLVM_PATH"}
    env["LLVM_ROOT"] = str(root)
    return subprocess.run(["bash", str(ROOT / "scripts" / "bootstrap.sh"), "check-llvm"], env=env,
                          capture_output=True, text=True).returncode


@pytest.mark.parametrize("files, found", [
    ([], False),
    (["usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", "usr/lib/llvm-14/lib/libLLVM-14.so"], False),
    (["usr/lib/x86_64-linux-gnu/libLLVM-19.so.1"], True),           # Debian/Ubuntu libllvm19 only
    (["usr/lib/llvm-17/lib/libLLVM-17.so"], True),                  # only the llvm-N tree
    (["usr/lib/aarch64-linux-gnu/libLLVM.so.20.1"], True),          # the newer soname
])
def test_bootstrap_detects_libllvm_whichever_layout_matches(tmp_path, files, found):
    for f in files:
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_bytes(b"")
    assert _have_llvm(tmp_path) == (0 if found else 1)
