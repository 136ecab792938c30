#!/usr/bin/env bash
# The main job: the job server with its worker processes and the 3D viewer, on embedded
# defaults (data under ./data, SQLite, local worker processes). Extra arguments go to
# `pipebed serve` (e.g. --port 8001 --workers 2).
#
# Before the server starts, `pipebed compile` fills the kernel cache (NUMBA_CACHE_DIR, default
# .cache/numba of this checkout, shared by the CLI, the server and its workers): about 2 minutes
# the first time on a 2-core machine, 4 s afterwards, so that the first job starts stepping at
# once (docs/performance.md, First run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/pipebed compile
exec .venv/bin/pipebed serve --data-dir "${PIPEBED_DATA_DIR:-data}" "$@"
