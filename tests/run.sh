#!/usr/bin/env bash
# The project's one test command (README, .ci/run): install into .venv, lint, check the import
# contracts, run every test. Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
# cyclictest (Debian's rt-tests) is the benchmark's timing floor; its test runs it briefly.
if ! command -v cyclictest >/dev/null && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq rt-tests >/dev/null
fi
# Debian's Chromium for the console's browser tests (Playwright's own download cannot work
# here); the pair of versions is printed since the docs name the pair known to work.
if ! command -v chromium >/dev/null && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq chromium >/dev/null
fi
bash scripts/env.sh test
command -v chromium >/dev/null && chromium --version
.venv/bin/python -c "import importlib.metadata as m; print('playwright', m.version('playwright'))"
.venv/bin/python -m ruff check .
.venv/bin/lint-imports
.venv/bin/python -m pytest "$@"
