#!/usr/bin/env bash
# The test suite: lint, then every test not marked slow (the long validations are scripts under
# benchmarks/ that write into docs/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
export NUMBA_NUM_THREADS=${NUMBA_NUM_THREADS:-2}
.venv/bin/ruff check .
# The kernels first, the two precisions at once (on an empty cache 177 s here, against 317 s
# in one process, which the tests spent inside themselves before; seconds once cached).
.venv/bin/pipebed compile
.venv/bin/python -m pytest -q --timeout=900 "$@"
