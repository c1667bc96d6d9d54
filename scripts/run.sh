#!/usr/bin/env bash
# Install and start the console on the simulated stereo bench. Extra arguments go to
# laser-console (e.g. --port 8001 --mode mono).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/laser-console "$@"
