#!/usr/bin/env bash
# Benchmark on the shared real pairs (../shared/data/pairs.csv, 17 pairs with ground truth).
#
#   benchmarks/run_shared.sh [OUT_DIR] [more options of `bufferx benchmark`...]
#   METHODS=fpfh-ransac,fpfh-fgr,kiss-matcher benchmarks/run_shared.sh /tmp/peers --timeout 120
#
# Environment: METHODS (default: both bufferx presets and the three peers), WORKERS (1),
# TIMEOUT (600 s per pair), PYTHON (the project's .venv python). A rerun with the same
# OUT_DIR resumes: pairs already in its results.csv are skipped.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
pairs="$root/../shared/data/pairs.csv"
out="${1:-$root/benchmarks/results/shared-pairs}"
shift $(( $# > 0 ? 1 : 0 ))
python="${PYTHON:-$root/.venv/bin/python}"
methods="${METHODS:-bufferx,bufferx-lite,fpfh-ransac,fpfh-fgr,kiss-matcher}"

if [[ ! -f "$pairs" ]]; then
    echo "error: $pairs not found (the shared data folder sits beside the project)" >&2
    exit 2
fi

PYTHONPATH="$root/src${PYTHONPATH:+:$PYTHONPATH}" exec "$python" -m bufferx.bench.command \
    pairs "$pairs" --methods "$methods" --out "$out" \
    --workers "${WORKERS:-1}" --timeout "${TIMEOUT:-600}" "$@"
