#!/usr/bin/env bash
# baselines/learned/mppo-spaced-shield-r1.zip (+ .rules): MaskablePPO, one shared [64, 64] policy,
# 10x5 robot on flat ground, r=1 observations, the local-connectivity shield, "spaced" turns
# (each training round only modules of one (x mod 3, y mod 3) class may move: a valid sequential
# schedule, so no training split), local progress credit, a width penalty against stretching,
# 900-round episodes. Shipped deterministic, tabulated into a rule file.
# 6,000,000 agent-steps, about 2.6 minutes on the 2-core development machine.
# --batch-size 4096 is the minibatch the shipped file was trained with (the default was 4096 then;
# it is now an eighth of the rollout, 3200 here): without it the rerun trains a different network.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=passive
PY=${PY:-.venv/bin/python}
$PY train/maskable_ppo.py --reward local --turns spaced --width-penalty 1.0 --max-cycles 900 --gamma 0.995 \
    --batch-size 4096 --total-timesteps 6000000 --seed 0 --save-path runs/mppo-spaced-shield-r1/model.zip --no-progress-bar
$PY train/ship.py runs/mppo-spaced-shield-r1/model.zip baselines/learned/mppo-spaced-shield-r1.zip
