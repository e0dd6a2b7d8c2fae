#!/usr/bin/env bash
# baselines/learned/mppo-sync-shield-r1.zip: MaskablePPO, one shared [64, 64] policy for all 50
# modules of a 10x5 robot on flat ground, r=1 (3x3) observations, the env's own round semantics
# (every module chooses on the round's opening state), the local-connectivity shield, per-module
# progress credit ("local" reward). Shipped as a *sampled* controller (its argmax deadlocks).
# 5,000,000 agent-steps, about 4.5 minutes on the 2-core development machine.
# --batch-size 4096 is the minibatch the shipped file was trained with (the default was 4096 then;
# it is now an eighth of the rollout, 3200 here).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_WAIT_POLICY=passive
PY=${PY:-.venv/bin/python}
$PY train/maskable_ppo.py --reward local --batch-size 4096 --total-timesteps 5000000 --seed 0 \
    --save-path runs/mppo-sync-shield-r1/model.zip --no-progress-bar
$PY train/ship.py runs/mppo-sync-shield-r1/model.zip baselines/learned/mppo-sync-shield-r1.zip --sampled
