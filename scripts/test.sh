#!/usr/bin/env bash
# Install what the tests need (venv, test extras, Debian Chromium) and run every test:
# lint, unit/property/API tests, browser (e2e) tests. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
.venv/bin/ruff check .
mkdir -p artifacts
.venv/bin/python -m pytest -ra --durations=25 "$@"
