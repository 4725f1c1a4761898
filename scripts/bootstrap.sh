#!/usr/bin/env bash
# Set up diffcap on a fresh machine (venv, pip, libLLVM >= 16) and run a job:
#   bash scripts/bootstrap.sh demo   # set up, then run the main job on the built-in example
#   bash scripts/bootstrap.sh test   # set up, then run the test suite
#   bash scripts/bootstrap.sh check-llvm   # only say whether libLLVM >= 16 is present (exit 0 / 1)
# Idempotent: a second run reuses .venv and skips what is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
job="${1:-demo}"; shift || true

# libLLVM >= 16 for Mitsuba's LLVM backend (14/15 crash inside Mitsuba). Each pattern is tested on
# its own (an unmatched glob stays literal and fails -e), so one missing layout never hides another.
# LLVM_ROOT prefixes the search paths (the tests point it at a fake tree; empty on a real machine).
have_llvm() {
  local root="${LLVM_ROOT:-}" f
  if [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -f "$DRJIT_LIBLLVM_PATH" ]; then return 0; fi
  for f in "$root"/usr/lib/*/libLLVM-1[6-9]*.so* "$root"/usr/lib/*/libLLVM-[2-9][0-9]*.so* \
           "$root"/usr/lib/*/libLLVM.so.1[6-9]* "$root"/usr/lib/*/libLLVM.so.[2-9][0-9]* \
           "$root"/usr/lib/llvm-1[6-9]/lib/libLLVM*.so* "$root"/usr/lib/llvm-[2-9][0-9]/lib/libLLVM*.so*; do
    if [ -e "$f" ]; then return 0; fi
  done
  return 1
}
if [ "$job" = "check-llvm" ]; then have_llvm && echo "bootstrap: libLLVM >= 16 found" && exit 0; echo "bootstrap: libLLVM >= 16 not found"; exit 1; fi
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  for c in python3.11 python3; do
    if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY="$c"; break; fi
  done
fi
[ -n "$PY" ] || { echo "bootstrap: Python 3.11 is required (set PYTHON=/path/to/python3.11)" >&2; exit 1; }

if ! have_llvm; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "bootstrap: installing libllvm19 (Mitsuba's LLVM backend needs libLLVM >= 16)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
    have_llvm || { echo "bootstrap: libllvm19 installed but no libLLVM >= 16 found under /usr/lib" >&2; exit 1; }
  else
    echo "bootstrap: libLLVM >= 16 not found; run as root: apt-get update && apt-get install -y libllvm19" >&2; exit 1
  fi
fi

if [ ! -x .venv/bin/python ]; then "$PY" -m venv .venv; fi
stamp=.venv/.diffcap-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch is pinned to the CPU build that lies on disk here; a looser spec may pull a CUDA build.
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[test]"
  touch "$stamp"
fi
.venv/bin/diffcap doctor >/dev/null || { .venv/bin/diffcap doctor; exit 1; }

case "$job" in
  demo) exec .venv/bin/diffcap demo --out "${DEMO_OUT:-runs/demo}" "$@" ;;
  test) exec .venv/bin/python -m pytest -q "$@" ;;
  setup) echo "bootstrap: ready (.venv)";;
  *) echo "bootstrap: unknown job '$job' (demo, test, setup)" >&2; exit 2 ;;
esac
