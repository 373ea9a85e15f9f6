#!/usr/bin/env bash
# The one-GPU device check (benchmarks/gpu_check.py): smoke training, training throughput fp32 vs bf16,
# inference latency, data pipeline -> <out>/gpu_check.json and <out>/gpu_check.md.
#   benchmarks/gpu_check.sh [--out DIR] [--cpu-dry-run] [--only smoke throughput latency data]
# PYTHON picks the interpreter (default: the repository's .venv/bin/python); relative paths stay relative to
# the folder it is called from.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
exec "${PYTHON:-$root/.venv/bin/python}" "$root/benchmarks/gpu_check.py" "$@"
