#!/usr/bin/env bash
# The comparison table of baselines/README.md: shipped learned controllers against the rule sets,
# by the benchmark protocol (PolicyRunner, batch 16, seed 0, 1000 rounds per task).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=passive
PY=${PY:-.venv/bin/python}
$PY train/evaluate.py five eight twentytwo \
    baselines/learned/mppo-sync-shield-r1.zip baselines/learned/mppo-spaced-shield-r1.zip \
    --tasks "10x5/flat;3x2/flat;20x10/flat;10x5/step:x=16,h=2;10x5/step:x=16,h=5"
