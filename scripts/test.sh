#!/usr/bin/env bash
# Install what the tests need (venv, test extras, Debian Chromium) and run every test:
# lint, unit/property/API tests, browser (e2e) tests.
#
# Without arguments the tests run in two phases:
# 1. everything but the browser tests, on two pytest-xdist workers (whole files per worker,
#    so a file's fixtures stay in one process); these tests already hold with the machine
#    busy, and sharing it with each other is one more kind of "other work going on";
# 2. the browser tests, alone and one at a time: they measure the page, the heartbeats and
#    the console's loop as a user's machine runs them, so they do not share it with phase 1.
# Both phases always run; the script fails if either did.
# With arguments, one pytest run gets them (e.g. `-m "not e2e"`, `-k presence`, `-n 2`).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
.venv/bin/ruff check .
mkdir -p artifacts
if [ $# -gt 0 ]; then
    exec .venv/bin/python -m pytest -ra --durations=25 "$@"
fi
status=0
.venv/bin/python -m pytest -ra --durations=25 -m "not e2e" -n 2 --dist loadfile || status=$?
browser=0
.venv/bin/python -m pytest -ra --durations=10 -m e2e || browser=$?
if [ "$status" -eq 0 ]; then status=$browser; fi
exit "$status"
