#!/usr/bin/env bash
# baselines/learned/evolved-twostate-s1.rules: train/evolve.py --states 2, a (mu+lambda) search over
# two-state 3x3 tables (one state bit, a sparse table over the 2 * 4**8 neighbourhoods, every move
# legal and locally split-safe), seeded with twentytwo (tabulated, shielded), the stateless
# evolved-steady-s2 table and the 3x3 crops of the 5- and 8-rule sets; fitness the board's own
# cell score on ten suite-v1 tasks over seeds 100 and 101 (the board plays 0-9), ranked by its
# mean, then its minimum. 20 minutes on the shared 2-core development machine (time-budgeted:
# another machine or load gets through a different number of generations).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1
PY=${PY:-.venv/bin/python}
$PY train/evolve.py --states 2 \
    --tasks flat-3x2,flat-6x3,flat-10x5,flat-20x10,bumps-h1,bumps-h2,bumps-h3,bumps-h4,wall-h5,layers-6x3x3 \
    --suite v1 --task-seeds 100,101 --init rules/twentytwo.rules,baselines/learned/evolved-steady-s2.rules --init-eight \
    --looks 20 --time-budget-s 1200 --generations 100000 --seed 1 --out runs/evolve/evolved-twostate-s1.rules
cp runs/evolve/evolved-twostate-s1.rules baselines/learned/evolved-twostate-s1.rules
cp runs/evolve/evolved-twostate-s1.json baselines/learned/evolved-twostate-s1.json
