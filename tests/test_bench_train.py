"""benchmarks/bench_train.py finishes on a tiny budget and reports every rate it names."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

REPO = Path(__file__).resolve().parents[1]


def test_bench_train_runs_briefly() -> None:
    env = {**os.environ, "OMP_WAIT_POLICY": "passive", "NUMBA_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "benchmarks/bench_train.py", "--skip-sb3", "--cycles", "1", "--seconds", "0.1",
         "--threads", "1", "--json"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout)
    for key in ("bare_env", "torch_ppo", "torch_ppo_per_cpu_s", "torch_ppo_vs_bare"):
        assert report[key] > 0
