#!/usr/bin/env bash
# Set-up shared by scripts/serve.sh and scripts/test.sh: a virtual environment with pipebed
# installed (editable) with the server, viewer, plot and Dask extras (`.[all]`), the test extras
# when asked, and Debian's chromium for the browser tests.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
if [ "${1:-}" = "test" ]; then
  .venv/bin/python -m pip install --quiet -e ".[test]"
  if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ]; then
      (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) \
        >/dev/null 2>&1 || echo "setup: could not install chromium; the browser tests will skip"
    else
      echo "setup: chromium is missing (apt-get install chromium); the browser tests will skip"
    fi
  fi
else
  .venv/bin/python -m pip install --quiet -e ".[all]"
fi
