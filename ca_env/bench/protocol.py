"""One evaluation protocol for every policy: random round-robin, fixed seed, fixed rounds.

:func:`evaluate` is the one function that scores a policy: the benchmark, the training scripts'
closing evaluation and ``train/evaluate.py`` all call it. A task is built from the env id it
names (:func:`task_config`: the id's registered kwargs, overridden by the task's), played under
the paper's semantics, the env's ``schedule="turns"`` (each module acts on what it sees at its
own turn). :func:`evaluate` takes any :class:`ca_env.policies.Policy` and dispatches:

* :class:`~ca_env.policies.RulePolicy` -> the compiled :class:`~ca_env.core.simulator.Simulator`
  (the fast path; identical semantics to the executor, see ``tests/test_bench.py``);
* anything else -> :class:`ca_env.policies.runner.PolicyRunner` (the paper's exact semantics: each
  module observes at its own turn under random round-robin).

Both are stepped one round at a time so the trace has every round's centroid, westmost column
and connectivity (a Python loop over rounds, never over modules).
"""

from __future__ import annotations

import hashlib
import importlib.resources
import importlib.util
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ca_env.bench.scoring import CellMetrics, Trace, measure
from ca_env.bench.suite import Task
from ca_env.core import kernels as K
from ca_env.core.simulator import first_round
from ca_env.envs.config import EnvConfig
from ca_env.envs.registration import env_config
from ca_env.policies import Policy, RulePolicy, make_policy

SCHEDULER = "round-robin"

#: the policies on the board from the start, in this order; those whose file is missing are skipped
REFERENCE_POLICIES = ("five", "eight", "twentytwo", "switch", "random", "stay")


def available_reference_policies() -> list[str]:
    """The reference policies whose definitions exist in this checkout."""
    out = []
    for spec in REFERENCE_POLICIES:
        if spec in ("five", "eight", "twentytwo"):
            if not importlib.resources.files("ca_env.rulesets").joinpath(f"{spec}.rules").is_file():
                continue
        elif spec == "switch" and _switch_factory() is None:
            continue
        out.append(spec)
    return out


def _switch_factory() -> Any:
    """The rule-set switcher's policy class, when ``ca_env.policies.switching`` provides one."""
    if importlib.util.find_spec("ca_env.policies.switching") is None:
        return None
    import ca_env.policies.switching as switching

    for attr in ("make_switch_policy", "SwitchingPolicy", "SwitchPolicy"):
        if hasattr(switching, attr):
            return getattr(switching, attr)
    return None


def resolve_policy(spec: str) -> Policy:
    """A policy from a leaderboard spec: a reference name, a rule file or a checkpoint path."""
    if spec == "switch":
        factory = _switch_factory()
        if factory is None:
            raise ValueError("policy 'switch': ca_env.policies.switching provides no switching policy yet")
        return factory()
    return make_policy(spec)


def policy_digest(spec: str) -> str:
    """Hash of what defines the policy (rule text, checkpoint bytes), so stale rows are noticed."""
    h = hashlib.sha256(spec.encode())
    path = Path(spec)
    if path.is_file():
        h.update(path.read_bytes())
    else:
        rules = importlib.resources.files("ca_env.rulesets").joinpath(f"{spec}.rules")
        if rules.is_file():
            h.update(rules.read_bytes())
        elif spec == "switch":
            for name in ("eight.rules", "twentytwo.rules"):
                h.update(importlib.resources.files("ca_env.rulesets").joinpath(name).read_bytes())
            found = importlib.util.find_spec("ca_env.policies.switching")
            if found is not None and found.origin:
                h.update(Path(found.origin).read_bytes())
        else:
            policy = resolve_policy(spec)
            h.update(f"{type(policy).__module__}.{type(policy).__qualname__}".encode())
    return h.hexdigest()[:16]


@dataclass
class Evaluation:
    metrics: CellMetrics
    evaluator: str  # "simulator" or "policy-runner"
    snapshots: list[tuple[np.ndarray, np.ndarray]]  # (pos, state) copies, when asked for
    terrain: Any  # the Terrain the run used (for pictures)


def uses_fast_path(policy: Policy) -> bool:
    """A plain rule set (act() not overridden) runs on the compiled Simulator."""
    return isinstance(policy, RulePolicy) and type(policy).act is RulePolicy.act


def task_config(task: Task) -> EnvConfig:
    """The world a task plays: its env id's configuration with the task's kwargs, under the
    benchmark's schedule (a bad task fails here with the env's own error)."""
    config, _ = env_config(task.env_id, **task.env_kwargs(), schedule="turns")
    if config.scheduler != SCHEDULER:
        raise ValueError(f"task {task.name}: the protocol runs {SCHEDULER}, not {config.scheduler}")
    return config


def _make_driver(policy: Policy, task: Task, seed: int) -> tuple[Any, str]:
    """An object with ``.run(rounds)`` and ``.world`` that plays the task with this policy."""
    config = task_config(task)
    if uses_fast_path(policy):
        from ca_env.core.simulator import Simulator
        from ca_env.rulelang import load_rules

        sim = Simulator(
            load_rules(policy.rules),
            shape=config.shape,
            terrain=config.terrain,
            scheduler=SCHEDULER,
            seed=seed,
        )
        return sim, "simulator"
    return _policy_runner(policy, config, seed=seed, policy_seed=seed), "policy-runner"


def _policy_runner(policy: Policy, config: EnvConfig, **seeding: Any) -> Any:
    """The exact round-robin executor on the task's world (``seed=`` or ``seeds=``)."""
    from ca_env.policies.runner import PolicyRunner

    return PolicyRunner(
        policy,
        shape=config.shape,
        terrain=config.terrain,
        scheduler=SCHEDULER,
        check_connectivity=True,
        **seeding,
    )


@contextmanager
def _single_numba_thread() -> Iterator[None]:
    """One world per run: numba's thread pool only adds wake-up latency to every per-round call
    (measured 140 us -> 45 us a round on a loaded 2-core machine), so run single-threaded."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def evaluate(policy: Policy, task: Task, seed: int, snapshot_every: int = 0) -> Evaluation:
    """Play ``task`` for its fixed rounds with ``policy`` under random round-robin from ``seed``.

    ``snapshot_every > 0`` also keeps (positions, states) at the start and every that many rounds
    (and after the last), for GIFs.
    """
    with _single_numba_thread():
        return _evaluate(policy, task, seed, snapshot_every)


def batches_seeds(policy: Policy) -> bool:
    """Whether :func:`evaluate_seeds` plays all seeds of a cell in one batch for this policy:
    a deterministic policy that is not a plain rule set (those run on the compiled Simulator,
    one seed at a time, already fast); a sampled one draws per call, so batching would change
    its draws, and it keeps one run per seed."""
    return not uses_fast_path(policy) and policy.deterministic


def evaluate_seeds(
    policy: Policy, task: Task, seeds: Sequence[int], snapshot_every: int = 0
) -> list[Evaluation]:
    """``[evaluate(policy, task, s) for s in seeds]``, the same rows, faster where it can be.

    Where :func:`batches_seeds` holds, one :class:`~ca_env.policies.runner.PolicyRunner` plays
    every seed at once (world b on the schedule of seed ``seeds[b]``), so each batched policy
    call covers all seeds: a learned network's forward pass is paid once a pass, not once a
    pass per seed.
    """
    seeds = [int(s) for s in seeds]
    if len(seeds) <= 1 or not batches_seeds(policy):
        return [evaluate(policy, task, s, snapshot_every) for s in seeds]
    config = task_config(task)
    with _single_numba_thread():
        runner = _policy_runner(policy, config, seeds=seeds, policy_seed=seeds[0])
        return _trace(runner, "policy-runner", task, snapshot_every)


def _evaluate(policy: Policy, task: Task, seed: int, snapshot_every: int) -> Evaluation:
    driver, evaluator = _make_driver(policy, task, seed)
    return _trace(driver, evaluator, task, snapshot_every)[0]


def _trace(driver: Any, evaluator: str, task: Task, snapshot_every: int) -> list[Evaluation]:
    """Play the task's rounds on every world of ``driver`` and measure each world's trace."""
    world = driver.world
    rounds = task.rounds
    n, batch = world.modules, world.batch
    centroid = np.empty((batch, rounds), dtype=np.float64)
    #: per round: westmost x, eastmost x, lowest y, highest y, pieces, largest piece (stats columns)
    columns = (K.S_MIN_X, K.S_MAX_X, K.S_MIN_Y, K.S_MAX_Y, K.S_COMPONENTS, K.S_LARGEST)
    per_round = np.empty((len(columns), batch, rounds), dtype=np.int64)
    start = world.start_sum_x / n
    start_min_x = int(world.pos[0, :, 0].min())
    snapshots: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(batch)]

    def snap() -> None:
        for b in range(batch):
            snapshots[b].append((world.pos[b].copy(), world.state[b].copy()))

    if snapshot_every > 0:
        snap()
    for r in range(rounds):
        driver.run(1)
        world = driver.world  # a runner may replace arrays when the window grows
        stats = world.stats
        centroid[:, r] = stats[:, K.S_SUM_X] / n
        per_round[:, :, r] = stats[:, columns].T
        if snapshot_every > 0 and ((r + 1) % snapshot_every == 0 or r + 1 == rounds):
            snap()
    min_x, max_x, min_y, max_y, comps, largest = per_round
    shape = world.shape
    out = []
    for b in range(batch):
        stats = world.stats[b]
        trace = Trace(
            start_centroid_x=float(start[b]),
            centroid_x=centroid[b],
            min_x=min_x[b],
            components=comps[b],
            largest=largest[b],
            modules=n,
            deadlock_round=first_round(stats[K.S_DEADLOCK]),
            moves=int(stats[K.S_MOVES]),
            max_x=max_x[b],
            min_y=min_y[b],
            max_y=max_y[b],
            start_min_x=start_min_x,
            shape=(shape.width, shape.height, shape.depth),
            airborne_rounds=int(stats[K.S_AIRBORNE_ROUNDS]),
            first_airborne_round=first_round(stats[K.S_FIRST_AIRBORNE]),
            livelock_round=first_round(stats[K.S_LIVELOCK]),
        )
        out.append(Evaluation(measure(trace, task.pass_x), evaluator, snapshots[b], world.terrain))
    return out
