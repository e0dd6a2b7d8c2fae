#!/usr/bin/env bash
# runs/torch-ppo-spaced-shield-r1/model.pt (+ .rules): train/torch_ppo.py, one shared [64, 64]
# policy, 10x5 robot on flat ground, r=1 observations, the local-connectivity shield, "spaced"
# turns, local progress credit, a width penalty against stretching, 900-round episodes: the
# settings of mppo_spaced_shield_r1.sh on the torch-native trainer, 64 worlds.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1
PY=${PY:-.venv/bin/python}
$PY train/torch_ppo.py --reward local --turns spaced --width-penalty 1.0 --max-cycles 900 --gamma 0.995 \
    --total-timesteps 6000000 --seed 0 --save-path runs/torch-ppo-spaced-shield-r1/model.pt --no-progress-bar \
    --eval-rounds 1000 --eval-batch 4
