#!/usr/bin/env bash
# The project's virtual environment: make .venv (once) and install the project into it, with
# the extras named ("test" for the test tools). Both README commands use it, so a system
# Python that refuses installs outside a virtual environment (PEP 668) is never touched.
# It also installs the web console's uPlot into web/node_modules (npm ci, from the lock file).
#   bash scripts/env.sh [EXTRA]
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    if ! python3 -m venv --help >/dev/null 2>&1 || ! python3 -c "import ensurepip" 2>/dev/null; then
        # Debian and Ubuntu ship venv apart from python3
        if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
            apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
        else
            echo "scripts/env.sh: python3 cannot make a virtual environment; install python3-venv" >&2
            exit 1
        fi
    fi
    python3 -m venv .venv
fi
target="."
[ $# -gt 0 ] && target=".[$1]"
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e "$target"
# The console's plotting library and the service's /docs page (uPlot, swagger-ui-dist),
# pinned by web/package-lock.json (Debian ships npm apart from node). Done again only when the
# lock file is newer than the installed copy. No package's install scripts run: these are
# static files, and one of swagger-ui-dist's dependencies would only report the install.
if ! command -v npm >/dev/null && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq npm >/dev/null
fi
if command -v npm >/dev/null; then
    if [ ! -f web/node_modules/.package-lock.json ] \
       || [ web/package-lock.json -nt web/node_modules/.package-lock.json ]; then
        npm ci --prefix web --silent --no-audit --no-fund --ignore-scripts >/dev/null
    fi
else
    echo "scripts/env.sh: npm is missing: no web console and no /docs page (install npm)" >&2
fi
