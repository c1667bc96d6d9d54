#!/usr/bin/env bash
# Install what the tests need (venv, test extras, Debian Chromium) and run every test:
# lint, unit/property/API tests, browser (e2e) tests, one at a time. Extra arguments go to
# pytest.
#
# `-m "not e2e" -n 2` runs the tests but the browser tests on two pytest-xdist workers, a
# quicker check (about 9 instead of 14 min here). It is not the default: two workers on
# this 2-core machine load it enough that the loop latches `loop_overrun` in tests that
# fire the laser (seen once in five clean-clone runs, 2026-12-22), a failure of the test.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
.venv/bin/ruff check .
mkdir -p artifacts
.venv/bin/python -m pytest -ra --durations=25 "$@"
