#!/usr/bin/env bash
# The one-command GPU check (bench/gpu_check.py): paper-config throughput in fp32/bf16 with compile off/on,
# and two 2-minute trainings; prints one JSON. About 7 minutes on one H100-class GPU; --quick on a laptop CPU.
#   bench/gpu_check.sh [--out gpu_check.json] [--quick] [--device cpu]
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
# GPU_CHECK_TIMEOUT_S=0: no limit (GNU timeout)
exec timeout "${GPU_CHECK_TIMEOUT_S:-480}" "$PYTHON" bench/gpu_check.py "$@"
