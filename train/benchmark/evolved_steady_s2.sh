#!/usr/bin/env bash
# baselines/learned/evolved-steady-s2.rules: as evolved_shield_s1.sh, but the fitness takes the
# velocity over the second half of 1,200-round runs only (--steady: a robot that merely stretches
# east slows down once it is a line; a gait keeps its speed), candidates ranked by the mean over shapes
# of min(ratio, 1) first. 13 minutes on the shared 2-core
# development machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1
PY=${PY:-.venv/bin/python}
$PY train/evolve.py --steady --select capped-mean --rounds 1200 --time-budget-s 780 --generations 100000 --seed 2 \
    --out runs/evolve/evolved-steady-s2.rules
cp runs/evolve/evolved-steady-s2.rules baselines/learned/evolved-steady-s2.rules
cp runs/evolve/evolved-steady-s2.json baselines/learned/evolved-steady-s2.json
