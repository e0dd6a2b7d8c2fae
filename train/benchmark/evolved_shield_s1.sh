#!/usr/bin/env bash
# baselines/learned/evolved-shield-s1.rules: train/evolve.py, a (mu+lambda) search over shielded
# stateless 3x3 lookup tables (every entry legal and locally split-safe), seeded with the 3x3
# crop of the 5-rule set and the tabulated mppo-spaced-shield-r1 table; fitness the min over
# flat 3x2, 6x3, 10x5, 20x10 of velocity / the 5-rule set's velocity (600 rounds, 2 worlds,
# compiled round-robin kernel). 25 minutes on the shared 2-core development machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1
PY=${PY:-.venv/bin/python}
$PY train/evolve.py --time-budget-s 1500 --generations 100000 --seed 1 --out runs/evolve/evolved-s1.rules
cp runs/evolve/evolved-s1.rules baselines/learned/evolved-shield-s1.rules
cp runs/evolve/evolved-s1.json baselines/learned/evolved-shield-s1.json
