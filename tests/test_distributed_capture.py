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

# RAY_AUTH_MODE=disabled: Ray 2.61's `ray start --head` aborts without an authentication token
# ("Token authentication is enabled but no authentication token was found") on a machine that has
# none; this module's head listens on 127.0.0.1 only, and its drivers get the same setting.
ENV = dict(os.environ, DIFFCAP_NO_PROGRESS="1", RAY_AUTH_MODE="disabled")
CAPTURE = ("capture_tiny", "--frames", "0:2", "--set", "static=true")  # 2 frames x 2 cameras = 4 tasks


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "diffcap", *map(str, args)], capture_output=True, text=True, env=ENV)


@pytest.fixture(scope="module")
def ray_address():
    """One local Ray head (2 CPUs) for the module, started by ``ray start --block`` in a session of its
    own; the drivers are subprocesses that join it by address. The pytest process never loads Ray's
    core worker: a fatal check in Ray's C++ threads aborts its host process, which here would end the
    whole suite (a CI run once died with SIGABRT minutes after this module's in-process Ray).
    Teardown ends only this head's processes (its process group and descendants), never another
    Ray on the machine (``ray stop`` would end every Ray of every user)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exe = str(Path(sys.executable).with_name("ray"))
    head = subprocess.Popen([exe, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port",
                             str(port), "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
                            start_new_session=True)
    address = f"127.0.0.1:{port}"
    try:
        t0 = time.time()
        while subprocess.run([exe, "status", "--address", address], capture_output=True, env=ENV).returncode != 0:
            assert head.poll() is None, f"ray start exited: {head.stderr.read()[-2000:]}"
            assert time.time() - t0 < 120, "the Ray head did not come up in 120 s"
            time.sleep(1.0)
        yield address, head.pid
    finally:
        family = [head.pid, *_descendants(head.pid)]
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in family:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            try:
                os.killpg(head.pid, sig)
            except ProcessLookupError:
                pass
            if sig == signal.SIGTERM:
                time.sleep(2.0)
        head.wait(timeout=30)


def _parents() -> dict[int, int]:
    """pid -> parent pid of every process now (from /proc/PID/stat)."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                out[int(d.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    return out


def _descendants(root: int) -> list[int]:
    """Every process below ``root`` (Ray's raylet, GCS and workers below this test's head)."""
    kids: dict[int, list[int]] = {}
    for pid, ppid in _parents().items():
        kids.setdefault(ppid, []).append(pid)
    out, todo = [], [root]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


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
    ray_address, _ = ray_address
    out = tmp_path / "cap"
    r = _cli("synth", "capture", *CAPTURE, "--performer", performer_dir, "--out", out, "--ray", ray_address)
    assert r.returncode == 0, r.stderr[-2000:]
    _assert_same(single, out)


def test_ray_recover_photometric_is_byte_identical(ray_address, single, tmp_path):
    ray_address, _ = ray_address
    from diffcap.cli import main

    args = ["recover", "photometric", str(single), "--preset", "photometric_sphere", "--set", "merge.size=64",
            "--set", "layer='rgb'", "--set", "recovery.shadowing=true", "--geometry", "truth"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    r = _cli(*args, "--out", tmp_path / "ray", "--ray", ray_address)
    assert r.returncode == 0, r.stderr[-2000:]
    _assert_same(tmp_path / "one", tmp_path / "ray")


def _task_pids(head_pid: int) -> list[int]:
    """This head's Ray workers running a diffcap task now (process title ``ray::diffcap_task``); other
    users' Ray workers on the machine are never touched."""
    pids = []
    for pid in _descendants(head_pid):
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::diffcap_task"):
                pids.append(pid)
        except OSError:
            pass
    return pids


@pytest.mark.slow  # ~2 min under load: two driver processes, one of them killed
def test_worker_and_driver_sigkill_then_rerun_is_byte_identical(ray_address, performer_dir, single, tmp_path):
    ray_address, head_pid = ray_address
    out = tmp_path / "cap"
    cmd = [sys.executable, "-m", "diffcap", "synth", "capture", *CAPTURE, "--performer", str(performer_dir),
           "--out", str(out), "--ray", ray_address]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    killed_worker, t0 = None, time.time()
    while time.time() - t0 < 180 and proc.poll() is None:
        pids = _task_pids(head_pid)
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
