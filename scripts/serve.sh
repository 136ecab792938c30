#!/usr/bin/env bash
# The main job: the job server with its worker processes and the 3D viewer, on embedded
# defaults (data under ./data, SQLite, local worker processes). Extra arguments go to
# `pipebed serve` (e.g. --port 8001 --workers 2).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.cache/numba}
exec .venv/bin/pipebed serve --data-dir "${PIPEBED_DATA_DIR:-data}" "$@"
