"""``--backend ray``: the same result as in-process for the same seed (skipped without ray)."""

from __future__ import annotations

import pytest

from ca_env.runtime.runner import RunConfig, run_messages

ray = pytest.importorskip("ray")


def test_ray_backend_matches_in_process() -> None:
    from ca_env.runtime.ray_backend import run_on_ray

    cfg = RunConfig(shape="4x3", rounds=5, seed=7)
    try:
        remote = run_on_ray([cfg], num_cpus=1)[0]
    finally:
        ray.shutdown()
    assert remote == run_messages(cfg)
