#!/usr/bin/env bash
# The test suite: lint, then every test not marked slow (the long validations are scripts under
# benchmarks/ that write into docs/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
export NUMBA_NUM_THREADS=${NUMBA_NUM_THREADS:-2}
.venv/bin/ruff check .
# The kernels first, the two precisions at once (on a fresh machine 175 s against the 300 s the
# tests spent compiling them one after the other; seconds once cached).
.venv/bin/pipebed compile
.venv/bin/python -m pytest -q --timeout=900 "$@"
