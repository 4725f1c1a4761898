"""``--ray``: ``synth capture`` (frames x cameras as Ray tasks) and ``recover photometric`` (a task
per frame) on a 2-CPU local Ray give the bytes of a single-process run, the capture also after a
worker and then the driver are killed with SIGKILL."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'diffcap[ray]')")

ENV = dict(os.environ, DIFFCAP_NO_PROGRESS="1")
CAPTURE = ("capture_tiny", "--frames", "0:2", "--set", "static=true")  # 2 frames x 2 cameras = 4 tasks


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "diffcap", *map(str, args)], capture_output=True, text=True, env=ENV)


@pytest.fixture(scope="module")
def ray_address():
    """One local Ray head (2 CPUs) for the module, started by ``ray start`` in its own processes; the
    drivers are subprocesses that join it by address. The pytest process never loads Ray's core
    worker: a fatal check in Ray's C++ threads aborts its host process, which here would end the
    whole suite (a CI run once died with SIGABRT minutes after this module's in-process Ray)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exe = str(Path(sys.executable).with_name("ray"))
    r = subprocess.run([exe, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                        "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"],
                       capture_output=True, text=True, env=ENV)
    assert r.returncode == 0, r.stderr[-2000:]
    yield f"127.0.0.1:{port}"
    subprocess.run([exe, "stop", "--force"], capture_output=True, env=ENV)


@pytest.fixture(scope="module")
def performer_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("perf") / "run"
    r = _cli("synth", "performer", "performer_tiny", "--out", out, "--seed", "0", "--frames", ":3")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def single(performer_dir, tmp_path_factory):
    """The single-process capture the Ray runs must reproduce byte for byte."""
    from diffcap.cli import main

    out = tmp_path_factory.mktemp("single") / "cap"
    assert main(["synth", "capture", *CAPTURE, "--performer", str(performer_dir), "--out", str(out)]) == 0
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def _assert_same(a_root: Path, b_root: Path) -> None:
    a, b = _files(a_root), _files(b_root)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
    ma, mb = (json.loads((r / "manifest.json").read_text()) for r in (a_root, b_root))
    assert ma["outputs"] == mb["outputs"] and mb["status"] == "complete"


def test_ray_capture_is_byte_identical(ray_address, performer_dir, single, tmp_path):
    out = tmp_path / "cap"
    r = _cli("synth", "capture", *CAPTURE, "--performer", performer_dir, "--out", out, "--ray", ray_address)
    assert r.returncode == 0, r.stderr[-2000:]
    _assert_same(single, out)


def test_ray_recover_photometric_is_byte_identical(ray_address, single, tmp_path):
    from diffcap.cli import main

    args = ["recover", "photometric", str(single), "--preset", "photometric_sphere", "--set", "merge.size=64",
            "--set", "layer='rgb'", "--set", "recovery.shadowing=true", "--geometry", "truth"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    r = _cli(*args, "--out", tmp_path / "ray", "--ray", ray_address)
    assert r.returncode == 0, r.stderr[-2000:]
    _assert_same(tmp_path / "one", tmp_path / "ray")


def _task_pids() -> list[int]:
    """Ray workers running a diffcap task now (their process title is ``ray::diffcap_task``)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "cmdline").read_bytes().startswith(b"ray::diffcap_task"):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


@pytest.mark.slow  # ~2 min under load: two driver processes, one of them killed
def test_worker_and_driver_sigkill_then_rerun_is_byte_identical(ray_address, performer_dir, single, tmp_path):
    out = tmp_path / "cap"
    cmd = [sys.executable, "-m", "diffcap", "synth", "capture", *CAPTURE, "--performer", str(performer_dir),
           "--out", str(out), "--ray", ray_address]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    killed_worker, t0 = None, time.time()
    while time.time() - t0 < 180 and proc.poll() is None:
        pids = _task_pids()
        if killed_worker is None and pids:
            killed_worker = pids[0]
            os.kill(killed_worker, signal.SIGKILL)      # Ray retries the task on another worker
        if (out / "frames" / "f0000" / "frame.json").exists() or (out / "frames" / "f0001" / "frame.json").exists():
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert killed_worker is not None, f"no task was seen running (driver said: {err[-2000:]})"
    done = [f for f in (0, 1) if (out / "frames" / f"f{f:04d}" / "frame.json").exists()]
    assert len(done) < 2, "the driver kill came too late to interrupt the capture"
    assert json.loads((out / "manifest.json").read_text())["status"] != "complete"
    assert _cli("synth", "check", out).returncode == 2
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _assert_same(single, out)
    assert _cli("synth", "check", out).returncode == 0


def test_ray_bad_address_is_one_line(performer_dir, tmp_path):
    r = _cli("synth", "capture", *CAPTURE, "--performer", performer_dir, "--out", tmp_path / "o",
             "--ray", "127.0.0.1:1")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("diffcap: error: --ray: could not connect")
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()  # refused before anything was written
