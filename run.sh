#!/usr/bin/env bash
# One entry point that does all the set-up on a fresh machine, then runs:
#   ./run.sh test      the whole test suite
#   ./run.sh demo      the main job (aed-rl demo: collect, train, evaluate; --quick for a smoke run)
# Set-up: Debian packages for headless MuJoCo rendering (Mesa EGL + OSMesa),
# a virtual environment in .venv (override with AED_VENV), the CPU wheel of
# torch, then this package with its extras (dev, hf, text, video, cluster, lerobot, trackers), so every test runs.
set -euo pipefail
cd "$(dirname "$0")"
VENV="${AED_VENV:-.venv}"
GL_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6"

install_system_packages() {
  local missing=()
  for p in $GL_PACKAGES; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  [ ${#missing[@]} -eq 0 ] && return 0
  if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
    echo "run.sh: please install: ${missing[*]} (needed for MuJoCo rendering)" >&2
    return 0
  fi
  local SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
  echo "run.sh: installing ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
}

setup_python() {
  if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
  fi
  local py="$VENV/bin/python"
  # Only reinstall when the project's dependencies changed.
  local stamp="$VENV/.aed-rl-installed"
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    "$py" -m pip install -q --upgrade pip
    # torch first, pinned: on this machine that takes the local CPU wheel; an
    # unpinned torch (or one pulled in by a dependency) is a multi-GB CUDA build.
    "$py" -m pip install -q "torch==2.13.0"
    "$py" -m pip install -q -e ".[dev,hf,text,video,cluster,lerobot,trackers]"
    touch "$stamp"
  fi
}

cmd="${1:-}"; shift || true
case "$cmd" in
  test)
    install_system_packages
    setup_python
    # pytest's exit 5 (no tests collected) is a failure too.
    # Two test processes of one torch thread each: the suite's pace on a 2-core machine
    # (AED_TEST_PROCESSES=0 runs it in this process).
    OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" "$VENV/bin/python" -m pytest -n "${AED_TEST_PROCESSES:-2}" "$@"
    ;;
  demo)
    install_system_packages
    setup_python
    "$VENV/bin/aed-rl" demo "$@"
    ;;
  *)
    echo "usage: ./run.sh test [pytest args] | ./run.sh demo [--quick]" >&2
    exit 2
    ;;
esac
