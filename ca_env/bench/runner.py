"""Run a suite: every (policy, task, seed) cell not yet stored, in parallel processes (or, with
``backend="ray"``, as Ray tasks on this machine or a cluster: :mod:`ca_env.bench.ray_backend`).

Workers evaluate cells and return plain dicts; the parent alone writes SQLite, one committed
row per finished cell, so killing the run at any moment keeps every finished cell and a rerun
continues with the rest. The cells of one (policy, task) whose policy plays seeds in one batch
(:func:`ca_env.bench.protocol.batches_seeds`: deterministic policies that are not rule files,
e.g. learned checkpoints) are claimed and evaluated together (:func:`evaluate_cells`), with
the rows one-seed evaluation gives; rule files and sampled policies go one cell at a time.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from ca_env.bench.identity import REPO_ROOT, canonical_spec
from ca_env.bench.protocol import (
    SCHEDULER,
    Evaluation,
    batches_seeds,
    evaluate,
    evaluate_seeds,
    policy_digest,
    resolve_policy,
    uses_fast_path,
)
from ca_env.bench.scoring import V2_COLUMNS
from ca_env.bench.store import ResultStore, claim_owner, keep_leases
from ca_env.bench.suite import Suite
from ca_env.core.world import parse_shape

#: values of ``run_suite(backend=...)`` / ``ca-env bench run --backend``
BACKENDS = ("process", "ray")
#: seconds a claim on a cell lasts unless its run renews it (every third of it, while it lives)
LEASE_S = 60.0
_PR_SET_PDEATHSIG = 1


def _end_with_parent(parent_pid: int) -> None:
    """Pool-worker initializer: the worker ends when the run that started it dies (even by SIGKILL),
    instead of finishing its cell for nobody. Linux: the kernel sends SIGKILL on the parent's death
    (prctl PR_SET_PDEATHSIG); everywhere: a thread polls the parent pid twice a second."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="ca-env-parent-watch", daemon=True).start()


@dataclass(frozen=True)
class Cell:
    policy: str
    task: str
    seed: int


def git_commit() -> str:
    """``git rev-parse HEAD`` of the checkout the package runs from, or "unknown" for an installed
    package (never the commit of whatever repository a venv happens to sit in)."""
    if REPO_ROOT is None or not (REPO_ROOT / ".git").exists():
        return "unknown"
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else "unknown"


def hardware() -> str:
    """CPU model, core count and OS, e.g. 'Intel(R) Xeon(R) ... x2, Linux-6.1-x86_64'."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu} x{os.cpu_count()}, {platform.platform(terse=True)}"


def evaluate_cell(suite: Suite, cell: Cell) -> dict[str, Any]:
    """Evaluate one cell and return its row (without commit, hardware and date)."""
    task = suite.task(cell.task)
    start = time.perf_counter()
    policy = resolve_policy(cell.policy)
    result = evaluate(policy, task, cell.seed)
    return _row(suite, cell, result, time.perf_counter() - start)


def evaluate_cells(suite: Suite, cells: Sequence[Cell]) -> list[dict[str, Any]]:
    """The rows of ``[evaluate_cell(suite, c) for c in cells]``, faster where it can be: cells of
    one (policy, task) whose policy batches seeds are played in one batch (every seed at once,
    :func:`~ca_env.bench.protocol.evaluate_seeds`, each row's ``wall_s`` an equal share of the
    batch's time); any other cells one at a time."""
    cells = list(cells)
    if len(cells) <= 1 or len({(c.policy, c.task) for c in cells}) != 1:
        return [evaluate_cell(suite, c) for c in cells]
    task = suite.task(cells[0].task)
    start = time.perf_counter()
    policy = resolve_policy(cells[0].policy)
    if not batches_seeds(policy):
        return [evaluate_cell(suite, c) for c in cells]
    results = evaluate_seeds(policy, task, [c.seed for c in cells])
    share = (time.perf_counter() - start) / len(cells)
    return [_row(suite, c, r, share) for c, r in zip(cells, results, strict=True)]


def _row(suite: Suite, cell: Cell, result: Evaluation, wall_s: float) -> dict[str, Any]:
    task = suite.task(cell.task)
    m = result.metrics
    return {
        "policy": cell.policy,
        "suite": suite.version,
        "suite_hash": suite.hash,
        "task": task.name,
        "env_id": task.env_id,
        "task_kwargs": json.dumps(task.kwargs, sort_keys=True),
        "seed": cell.seed,
        "rounds": m.rounds,
        "modules": m.modules,
        "velocity": m.velocity,
        "displacement": m.displacement,
        "passed": int(m.passed),
        "pass_round": m.pass_round,
        "connected_share": m.connected_share,
        "splits": m.splits,
        "first_split_round": m.first_split_round,
        "components_final": m.components_final,
        "largest_final": m.largest_final,
        "deadlock_round": m.deadlock_round,
        "moves": m.moves,
        "evaluator": result.evaluator,
        "scheduler": SCHEDULER,
        "wall_s": wall_s,
        **{c: getattr(m, c) for c in V2_COLUMNS},
    }


def _unit_rows(
    cell_fn: Callable[[Suite, Cell], dict[str, Any]], suite: Suite, unit: Sequence[Cell]
) -> list[dict[str, Any]]:
    """The rows of one unit of work: a batched group by :func:`evaluate_cells` when ``cell_fn``
    is the default, otherwise ``cell_fn`` cell by cell (units then hold one cell)."""
    if cell_fn is evaluate_cell:
        return evaluate_cells(suite, unit)
    return [cell_fn(suite, c) for c in unit]


def plan_cells(
    suite: Suite,
    policies: Sequence[str],
    tasks: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
) -> list[Cell]:
    """Every cell of the suite for these policies (tasks: all, or the names given, suite order;
    seeds: each task's, or those of them given: a budget for slow policies)."""
    names = [t.name for t in suite.tasks]
    if tasks:
        unknown = [t for t in tasks if t not in names]
        if unknown:
            raise KeyError(f"suite {suite.version} has no task {unknown[0]!r} (tasks: {', '.join(names)})")
        names = [n for n in names if n in set(tasks)]
    keep = set(seeds) if seeds is not None else None
    return [
        Cell(p, n, s)
        for n in names
        for p in policies
        for s in suite.task(n).seeds
        if keep is None or s in keep
    ]


def _cost(suite: Suite, cell: Cell, compiled: bool) -> float:
    """Rough relative cost, to start the long cells first and keep the pool's tail short."""
    task = suite.task(cell.task)
    per_module_round = 1.0 if compiled else 50.0
    return parse_shape(task.shape).modules * task.rounds * per_module_round


def run_suite(
    suite: Suite,
    store: ResultStore,
    policies: Sequence[str],
    tasks: Sequence[str] | None = None,
    workers: int = 1,
    rerun: bool = False,
    progress: bool = True,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    backend: str = "process",
    address: str | None = None,
    max_retries: int = 1,
    cell_fn: Callable[[Suite, Cell], dict[str, Any]] = evaluate_cell,
    lease_s: float = LEASE_S,
    poll_s: float = 0.5,
    seeds: Sequence[int] | None = None,
) -> dict[str, int]:
    """Evaluate the cells not stored yet (or stored for another policy digest) and store them.

    ``backend``: "process" (a local process pool of ``workers``; a cell error aborts the run) or
    "ray" (one Ray task per unit, local or on the cluster at ``address``; a cell that fails or
    loses its worker is retried ``max_retries`` times, then recorded in the store's failures).
    ``cell_fn`` evaluates one cell (tests substitute one that crashes). A unit of work is one
    cell, or, with the default ``cell_fn``, the cells of one (policy, task) whose policy batches
    seeds (:func:`evaluate_cells` plays them at once; their rows are written as it ends).
    ``seeds``: only these seeds of each task (a budget; the board marks the policy incomplete).
    Concurrent runs on one database share the cells: each claims a cell in the store before it
    starts it (``lease_s``, renewed while it runs) and waits (polling every ``poll_s``) for the
    cells another live run holds, taking them over should that run die.
    Returns counts: ``planned``, ``skipped`` (already stored), ``evaluated`` (rows written),
    ``by_other`` (only when nonzero: cells a concurrent run stored meanwhile) and, for the Ray
    backend, ``failed`` (cells recorded as failed).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    store.check_suite(suite.version, suite.hash)
    # one spelling per runner spec: an absolute path and a relative one are one policy's rows
    policies = list(dict.fromkeys(canonical_spec(p) for p in policies))
    digests = {p: policy_digest(p) for p in policies}
    # fail early on a bad spec, before any worker starts
    resolved = {p: resolve_policy(p) for p in policies}
    compiled = {p: uses_fast_path(policy) for p, policy in resolved.items()}
    # the cells of one (policy, task) that batch seeds are one unit of work (claimed, evaluated
    # and written together); a substituted cell_fn gets one cell a unit
    batched = {p: cell_fn is evaluate_cell and batches_seeds(policy) for p, policy in resolved.items()}
    cells = plan_cells(suite, policies, tasks, seeds)
    stored = store.stored_cells(suite.version)
    todo = [c for c in cells if rerun or stored.get((c.policy, c.task, c.seed)) != digests[c.policy]]
    common = {"git_commit": git_commit(), "hardware": hardware()}

    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"bench {suite.version}", unit="cell", dynamic_ncols=True)
    # Cells are claimed in the store before they start, so a concurrent run on the same file takes
    # the others; cells another live run holds are waited for, and taken over if it dies.
    owner = claim_owner()
    done_since = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds") if rerun else None
    ordered = sorted(todo, key=lambda c: -_cost(suite, c, compiled[c.policy]))
    remaining = {(c.policy, c.task, c.seed): c for c in ordered}
    units: dict[tuple[Any, ...], list[tuple[str, str, int]]] = {}
    for key in remaining:
        units.setdefault(key[:2] if batched[key[0]] else key, []).append(key)
    unit_of = {key: unit for unit, keys in units.items() for key in keys}
    tally = {"evaluated": 0, "failed": 0, "by_other": 0}

    def settle(keys: list[tuple[str, str, int]], by_other: bool) -> None:
        """Take ``keys`` off the work left (claimed by this run, or stored by another)."""
        for key in keys:
            unit = unit_of[key]
            units[unit].remove(key)
            if not units[unit]:
                del units[unit]
            if by_other:
                del remaining[key]
                tally["by_other"] += 1
                if bar is not None:
                    bar.update()

    def take(limit: int) -> list[list[Cell]]:
        """Claim up to ``limit`` units: each unit's first open cell in one transaction, then the
        rest of each unit claimed (whatever of it another live run does not hold)."""
        heads = [keys[0] for keys in units.values()]
        claimed, done = store.claim(suite.version, heads, digests, owner, lease_s, limit, done_since)
        settle(done, by_other=True)
        out = []
        for head in claimed:
            got = [head]
            settle(got, by_other=False)
            rest = list(units.get(unit_of[head], ()))
            if rest:
                more, done = store.claim(suite.version, rest, digests, owner, lease_s, len(rest), done_since)
                settle(done, by_other=True)
                settle(more, by_other=False)
                got += more
            out.append([remaining.pop(key) for key in got])
        return out

    def finish(row: dict[str, Any]) -> None:
        row.update(common)
        row["policy_digest"] = digests[row["policy"]]
        row["date"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        store.write(row)
        tally["evaluated"] += 1
        if on_row is not None:
            on_row(row)

    def fail(cell: Cell, error: str, attempts: int) -> None:
        store.write_failure(
            {
                "policy": cell.policy,
                "policy_digest": digests[cell.policy],
                "suite": suite.version,
                "suite_hash": suite.hash,
                "task": cell.task,
                "seed": cell.seed,
                "attempts": attempts,
                "error": error,
                "backend": backend,
                "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                **common,
            }
        )
        tally["failed"] += 1

    def finish_unit(rows: list[dict[str, Any]]) -> None:
        for row in rows:
            finish(row)
        if bar is not None:
            bar.update(len(rows))

    def fail_unit(unit: list[Cell], error: str, attempts: int) -> None:
        for cell in unit:
            fail(cell, error, attempts)
        if bar is not None:
            bar.update(len(unit))

    stop_leases = keep_leases(store.path, owner, lease_s) if todo else None
    try:
        if backend == "ray":
            from ca_env.bench.ray_backend import run_cells

            def unit_fn(suite: Suite, unit: list[Cell]) -> list[dict[str, Any]]:
                return _unit_rows(cell_fn, suite, unit)

            while remaining:
                batch = take(len(units))
                if not batch:
                    time.sleep(poll_s)
                    continue
                run_cells(
                    suite, batch, finish_unit, fail_unit, unit_fn, address=address, max_retries=max_retries
                )
        elif workers <= 1 or len(todo) <= 1:
            while remaining:
                batch = take(1)
                if not batch:
                    time.sleep(poll_s)
                    continue
                finish_unit(_unit_rows(cell_fn, suite, batch[0]))
        else:
            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=get_context("spawn"),
                initializer=_end_with_parent,
                initargs=(os.getpid(),),
            ) as pool:
                pending: dict[Any, list[Cell]] = {}
                try:
                    while remaining or pending:
                        # keep each worker busy with one claimed unit, no more: a concurrent run
                        # claims the rest
                        if remaining and len(pending) < workers:
                            for unit in take(workers - len(pending)):
                                pending[pool.submit(_unit_rows, cell_fn, suite, unit)] = unit
                        if not pending:
                            time.sleep(poll_s)
                            continue
                        done, _ = wait(list(pending), timeout=poll_s, return_when=FIRST_COMPLETED)
                        for fut in done:
                            del pending[fut]
                            finish_unit(fut.result())
                except BaseException:
                    # Ctrl-C or SIGTERM to this process alone: end the workers now rather than
                    # wait for their cells (minutes, for nobody); their claims are released below
                    for fut in pending:
                        fut.cancel()
                    workers = list((getattr(pool, "_processes", None) or {}).values())
                    for worker in workers:  # (before shutdown, which forgets them)
                        worker.kill()
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
    finally:
        if stop_leases is not None:
            stop_leases()
            try:
                store.release(owner)  # cells this run claimed but did not finish
            except Exception:  # noqa: BLE001 - a dead run's claims fall free anyway
                pass
        if bar is not None:
            bar.close()
    counts = {"planned": len(cells), "skipped": len(cells) - len(todo), "evaluated": tally["evaluated"]}
    if tally["by_other"]:
        counts["by_other"] = tally["by_other"]
    if backend == "ray":
        counts["failed"] = tally["failed"]
    return counts
