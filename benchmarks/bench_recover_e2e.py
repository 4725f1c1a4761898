"""Wall time, CPU time and peak memory of the real ``diffcap recover photometric`` command on a real capture folder.

The command runs as a child process (``python -m diffcap recover photometric CAPTURE --preset P
--geometry G --out TMP``), into a fresh output folder each time; its CPU time and peak RSS are the
child's own (``os.wait4`` resource usage: user + system seconds, ``ru_maxrss``). Everything a frame
costs is inside: EXR reads of the high-speed subframes, optical flow, the per-camera image maps,
the UV merge and the writes, plus the process start (imports, dome tables, UV rasterization and
the Dr.Jit kernel compile). To separate the per-frame cost from the start, the command runs twice:
on the first frame alone, then on the first two frames; their difference is what the second frame
cost (both are measured, nothing is extrapolated). ``--profile`` reruns the two-frame command under
cProfile and prints where its time goes.

Making the input: any capture folder works (``diffcap synth capture``). The paper-size input is the
three high-speed views at 4096 x 2304 (``views.high_speed_scale = 1``), too slow to render on a small
CPU machine; ``benchmarks/upsample_capture.py`` resamples a smaller capture's recorded images to that
size (a timing input). docs/SCALE.md says which folders were measured and how they were made.

Run:  .venv/bin/python benchmarks/bench_recover_e2e.py CAPTURE [--preset photometric_paper]
      [--geometry truth|DIR] [--frames 2] [--profile] [--set KEY=VALUE ...]
Goal: <= 10 s per frame on 2 CPU cores with peak RSS < 4 GB. Prints seconds, the
ratio to the goal and the peak RSS.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOAL_S, GOAL_MB = 10.0, 4096.0
"""the issue's goal: seconds per frame, peak RSS in MB"""

STAGES = {
    "EXR reads of the subframes": "subframe",
    "optical flow (DIS)": "flows_from_gray",
    "warps to the reference time": "warp",
    "pattern stacks (reads + flow + warps + sums)": "stream_stacks",
    "image maps: position image": "surface_image",
    "image maps: image-space recovery": "recover_image",
    "UV merge (Dr.Jit kernels)": "merge",
    "writes (views/<cam>.exr, maps.exr)": "write_exr",
}
"""profile rows printed by --profile: label -> function name (cumulative time; rows overlap)"""


def run_child(cmd: list[str], env: dict, cwd: str) -> tuple[float, float, float, int]:
    """(wall s, CPU s = user + system, peak RSS MB, exit status) of ``cmd`` run as a child process in
    ``cwd``. The child runs ``python -m diffcap``, which imports the package of its working folder
    first, so ``cwd`` must be the checkout being measured (PYTHONPATH alone does not select it). Its
    stderr goes to a file, so a chatty child can never block on a full pipe."""
    with tempfile.TemporaryFile() as err_file:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err_file)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            err_file.seek(0)
            sys.stderr.write(err_file.read().decode(errors="replace")[-4000:])
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0, p.returncode


def command(capture: str, out: str, args, frames: int, profile: str | None = None) -> list[str]:
    cmd = [sys.executable]
    if profile:
        cmd += ["-m", "cProfile", "-o", profile]
    cmd += ["-m", "diffcap", "recover", "photometric", capture, "--out", out, "--preset", args.preset,
            "--geometry", args.geometry, "--frames", f"{args.first}:{args.first + frames}"]
    for kv in args.set or ():
        cmd += ["--set", kv]
    return cmd


def print_profile(path: str, frames: int) -> None:
    """The cumulative seconds of the pipeline's stages in a cProfile dump (both frames together)."""
    st = pstats.Stats(path)
    rows = {}
    for (file, _, name), (_, _, _, cum, _) in st.stats.items():
        if "diffcap" in file or name == "warp" or name in ("subframe", "write_exr"):
            rows[name] = max(rows.get(name, 0.0), cum)
    print(f"where the time goes (cProfile, {frames} frames together; rows overlap, the profiler adds overhead):")
    for label, fn in STAGES.items():
        if fn in rows:
            print(f"   {label:46s} {rows[fn]:7.2f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture", help="capture folder (diffcap synth capture)")
    ap.add_argument("--preset", default="photometric_paper", help="eval/ preset of the recovery")
    ap.add_argument("--geometry", default="truth", help="'truth' or a 'diffcap recover geometry' folder")
    ap.add_argument("--first", type=int, default=0, help="first frame")
    ap.add_argument("--frames", type=int, default=2, help="frames of the longer run (>= 2)")
    ap.add_argument("--profile", action="store_true", help="also rerun the longer run under cProfile")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="preset override, passed on as given (the children run in the measured checkout: give paths absolute)")
    ap.add_argument("--keep", default=None,
                    help="write the outputs into a new folder under this one and keep them (default: a temporary folder)")
    ap.add_argument("--baseline", default=None, metavar="CHECKOUT",
                    help="also run another checkout's diffcap (e.g. an older commit's worktree) on the same folder, "
                         "after this one, and print the ratios")
    args = ap.parse_args()
    # the children run in the measured checkout's folder: every path they get is absolute
    args.capture = os.path.abspath(args.capture)
    args.keep = None if args.keep is None else os.path.abspath(args.keep)
    if os.path.isfile(args.preset):  # a preset file, not a name under eval/
        args.preset = os.path.abspath(args.preset)
    if args.geometry != "truth":
        args.geometry = os.path.abspath(args.geometry)
    if args.frames < 2:
        ap.error("--frames must be >= 2 (the per-frame cost is the difference of a 1-frame and an N-frame run)")
    from diffcap.capture.layout import CaptureFolder

    cap = CaptureFolder(args.capture)
    hs = cap.hs
    print(f"capture {args.capture}: {len(hs)} high-speed views {', '.join(f'{c.width}x{c.height}' for c in hs)}, "
          f"{cap.dome.subframes_per_frame} subframes a frame, frames {cap.frames}; preset {args.preset}"
          f"{' ' + ' '.join(args.set) if args.set else ''}; {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}")
    here = str(Path(__file__).resolve().parents[1])
    runs = {"this checkout": measure(args, here)}
    if args.baseline:
        runs["baseline " + args.baseline] = measure(args, str(Path(args.baseline).resolve()))
        (a, b) = runs.values()
        print(f"baseline / this checkout, per frame: wall {b[0] / a[0]:.2f}x, CPU {b[1] / a[1]:.2f}x; "
              f"peak RSS {b[2] / a[2]:.2f}x")


def measure(args, repo: str) -> tuple[float, float, float]:
    """Run the 1-frame and N-frame commands with ``repo``'s diffcap: (per-frame wall s, CPU s, peak RSS MB)."""
    env = dict(os.environ, PYTHONPATH=repo + os.pathsep + os.environ.get("PYTHONPATH", ""))
    print(f"-- diffcap of {repo}")
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
    with (contextlib.nullcontext(tempfile.mkdtemp(prefix="bench_recover_e2e_", dir=args.keep)) if args.keep
          else tempfile.TemporaryDirectory(prefix="bench_recover_e2e_")) as tmp:
        if args.keep:
            print(f"outputs kept in {tmp}")
        res = {}
        for n in (1, args.frames):
            wall, cpu, rss, rc = run_child(command(args.capture, os.path.join(tmp, f"out{n}"), args, n), env, repo)
            if rc != 0:
                sys.exit(f"recover photometric failed (exit {rc})")
            res[n] = (wall, cpu, rss)
            print(f"{n} frame(s): wall {wall:.2f} s, CPU {cpu:.2f} s, peak RSS {rss:.0f} MB")
        n = args.frames
        per_wall = (res[n][0] - res[1][0]) / (n - 1)
        per_cpu = (res[n][1] - res[1][1]) / (n - 1)
        print(f"per frame after the first ({n}-frame run minus 1-frame run): wall {per_wall:.2f} s, CPU {per_cpu:.2f} s")
        print(f"goal <= {GOAL_S:.0f} s a frame: {per_wall:.2f} s = {per_wall / GOAL_S:.2f} x the goal; "
              f"peak RSS {res[n][2]:.0f} MB = {res[n][2] / GOAL_MB:.2f} x the {GOAL_MB:.0f} MB goal")
        print(f"whole first frame, process start included: wall {res[1][0]:.2f} s, CPU {res[1][1]:.2f} s")
        if args.profile:
            prof = os.path.join(tmp, "profile.out")
            wall, _, _, rc = run_child(command(args.capture, os.path.join(tmp, "outp"), args, n, prof), env, repo)
            if rc != 0:
                sys.exit(f"recover photometric (profiled) failed (exit {rc})")
            print(f"profiled {n}-frame run: wall {wall:.2f} s")
            print_profile(prof, n)
    return per_wall, per_cpu, res[args.frames][2]

if __name__ == "__main__":
    main()
