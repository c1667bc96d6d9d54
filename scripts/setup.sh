#!/usr/bin/env bash
# Create .venv and install the project (and, with --test, what the tests need, including
# Debian's Chromium for the browser tests). Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
if [ "${1:-}" = "--test" ]; then
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    if ! command -v chromium >/dev/null 2>&1; then
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
    fi
    # Aravis (GenICam cameras) and what PyGObject builds against; its fake camera runs in the
    # backend tests. PyGObject < 3.51: later ones need GLib 2.80 (Debian 12 has 2.74).
    if ! dpkg -s gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev >/dev/null 2>&1; then
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq gir1.2-aravis-0.8 \
            aravis-tools libgirepository1.0-dev libcairo2-dev >/dev/null
    fi
    .venv/bin/python -m pip install --quiet -e '.[test,aravis]'
else
    .venv/bin/python -m pip install --quiet -e .
fi
