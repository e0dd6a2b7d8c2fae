"""`make bench` runs: both speed scripts finish on a tiny budget with the installed libraries
(pettingzoo 1.28 turned pursuit_v5 into a stub that raised from inside bench_env.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_WAIT_POLICY": "passive"}


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *argv], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=600
    )


def test_bench_core_runs_briefly() -> None:
    out = _run("benchmarks/bench_core.py", "--seconds", "0.05")
    assert out.returncode == 0, out.stderr
    assert "us/round" in out.stdout


def test_bench_env_runs_briefly_and_names_the_yardstick_it_measured() -> None:
    out = _run("benchmarks/bench_env.py", "--seconds", "0.02", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    figures = report["agent_steps_per_s"]
    assert figures["parallel_env_10x5"] > 0 and figures["vec_env_64x50"] > 0
    assert "pursuit_v5" in figures  # the old key stays
    version = figures["pursuit_version"]
    assert version is None or version.startswith("pursuit_v")
    if version != "pursuit_v5":
        assert isinstance(figures["pursuit_v5"], str)  # never a figure of another version


def test_bench_eval_runs_briefly_and_checks_its_rows() -> None:
    out = _run("benchmarks/bench_eval.py", "--tasks", "flat-3x2", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    row = report["tasks"]["flat-3x2"]
    assert row["rows_identical"] is True and row["seeds"] == 3
    assert row["batched_over_rules_wall"] == report["worst_batched_over_rules_wall"] > 0
    assert report["target_ratio"] == 3.0 and isinstance(report["target_met"], bool)
