"""Runs of the message runtime on Ray, across processes or machines (``--backend ray``).

Each run is one Ray actor that owns its event loop, so a seed gives the same result as
in-process (``--ray-actors runs``, the default). For every module of a run its own Ray actor,
in real time, see :mod:`ca_env.runtime.ray_actors` (``--ray-actors modules``).
"""

from __future__ import annotations

from typing import Any

from ca_env.runtime.runner import RunConfig, run_messages


def run_on_ray(configs: list[RunConfig], num_cpus: int | None = None) -> list[dict]:
    """Run each config on a Ray worker; results in the order given."""
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)

    class RunActor:
        def run(self, cfg: RunConfig) -> dict:
            return run_messages(cfg)

    actor: Any = ray.remote(RunActor)  # ray ships no stubs: the handle is untyped
    actors = [actor.remote() for _ in range(min(len(configs), num_cpus or 2))]
    futures = [actors[i % len(actors)].run.remote(cfg) for i, cfg in enumerate(configs)]
    return ray.get(futures)
