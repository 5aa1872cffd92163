#!/usr/bin/env bash
# The project's one test command (README, .ci/run): install, lint, run every test.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -e '.[test]'
python3 -m ruff check .
python3 -m pytest "$@"
