#!/usr/bin/env bash
# Make the development environment from nothing: system libraries, a virtualenv in .venv,
# and the project installed editable with its dev tools. Safe to run again; fast when done.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
VENV=.venv
STAMP=$VENV/.installed

# Open3D's wheel links libusb at import time; OpenCV/pybullet rendering need libGL and libgomp.
# The headless-browser tests (operator console, run report) drive Debian's chromium through
# Playwright, which never downloads a browser of its own here.
need=()
for pkg in libusb-1.0-0 libgl1 libgomp1 chromium; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
    echo "bootstrap: installing system packages: ${need[*]}" >&2
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO=sudo
    $SUDO apt-get update -qq
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "bootstrap: creating $VENV" >&2
    "$PY" -m venv "$VENV"
fi
if [ ! -f "$STAMP" ] || [ pyproject.toml -nt "$STAMP" ]; then
    echo "bootstrap: installing layup and its dependencies into $VENV" >&2
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q -e '.[dev]'
    touch "$STAMP"
fi
# The constrained IK's compiled kernels take about a minute to compile the first time; do it
# here, once, rather than inside the first plan. numba caches them next to their source.
KERNELS=$VENV/.ik-kernels
if [ ! -f "$KERNELS" ] || [ plans/robot/_ik_kernel.py -nt "$KERNELS" ] || [ plans/distance.py -nt "$KERNELS" ]; then
    echo "bootstrap: compiling the IK kernels (once, about a minute)" >&2
    "$VENV/bin/python" -c "from plans.robot.ik import warm_kernels; warm_kernels()"
    touch "$KERNELS"
fi
