"""The benchmark past one machine: every (policy, task, seed) cell one Ray task (the cells of
one (policy, task) one task for a policy that plays its seeds in one batch).

``ca-env bench run --backend ray`` starts a local Ray (all of this machine's CPUs) or, with
``--address ADDR``, joins a running cluster as it is (its nodes need ``ca_env`` installed at
the same commit; Ray 2.60 clusters use token authentication by default, and a driver given an
explicit address sends its token only with ``RAY_AUTH_MODE=token`` in its environment --
``--address auto`` on a cluster node needs nothing). Nothing here distributes work by hand: Ray schedules the tasks, retries a
task whose worker process died (``max_retries``) or whose cell raised (``retry_exceptions``),
and this driver -- the only writer of the SQLite file -- stores each row as it arrives, exactly
as the process backend does (:func:`ca_env.bench.runner.run_suite` plans, resumes and writes
for both). A cell that still fails after its retries is recorded in the store's ``failures``
table with its error, never dropped; the next run plans it again like any missing cell.

Needs the ``ray`` extra (``pip install 'ca-env[ray]'``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

from ca_env.bench.suite import Suite

#: retries of a cell after its first attempt (a worker death or an exception each use one)
DEFAULT_MAX_RETRIES = 1
#: longest error text stored for a failed cell
MAX_ERROR_CHARS = 4000

#: what a task runs: a cell (or a unit of cells) -> its row (or rows)
CellFn = Callable[[Suite, Any], Any]


class RayUnavailableError(RuntimeError):
    """``--backend ray`` asked for on an install without the ray extra."""


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(
            "--backend ray needs Ray: pip install 'ca-env[ray]' (or -c constraints.txt 'ray[rllib]')"
        ) from None
    return ray


def connect(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Join the cluster at ``address``, or start a local Ray when it is None; returns True when
    this call started or joined Ray (so the caller shuts it down), False when Ray was already up."""
    ray = _import_ray()
    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    else:
        # "local": a new Ray of our own, even where `ray start` left a cluster on this machine
        ray.init(
            address="local",
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            log_to_driver=False,
        )
    return True


def _error_text(exc: BaseException) -> str:
    """A failed cell's error for the database: the exception's own text, the Ray trace included."""
    text = str(exc).strip() or type(exc).__name__
    if len(text) > MAX_ERROR_CHARS:
        text = text[: MAX_ERROR_CHARS // 2] + "\n...\n" + text[-MAX_ERROR_CHARS // 2 :]
    return f"{type(exc).__name__}: {text}"


def run_cells(
    suite: Suite,
    cells: Sequence[Any],
    finish: Callable[[Any], None],
    fail: Callable[[Any, str, int], None],
    cell_fn: CellFn,
    address: str | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    num_cpus: int | None = None,
    on_done: Callable[[], None] | None = None,
) -> int:
    """Evaluate ``cells`` (longest first, as given) as Ray tasks; returns how many failed.

    ``finish(result)`` stores what a finished task returned and ``fail(cell, error, attempts)`` a
    cell that failed ``max_retries + 1`` times; both run here, on the driver, one at a time.
    ``cell_fn(suite, cell) -> result`` is what a task runs (the runner hands it units of cells,
    a unit's cells of one (policy, task) played in one batch, and gets their rows).
    """
    if max_retries < 0:
        raise ValueError(f"max_retries must be >= 0, got {max_retries}")
    if not cells:  # nothing to do: no need to start or join Ray
        return 0
    ray = _import_ray()
    started = connect(address, num_cpus)
    try:
        remote_cell = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=True)(cell_fn)
        suite_ref = ray.put(suite)
        pending = {remote_cell.remote(suite_ref, cell): cell for cell in cells}
        failed = 0
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    cell = pending.pop(ref)
                    try:
                        row = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # task error or worker death, retries spent
                        fail(cell, _error_text(exc), max_retries + 1)
                        failed += 1
                    else:
                        finish(row)
                    if on_done is not None:
                        on_done()
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        return failed
    finally:
        if started:
            ray.shutdown()


def projected_wall_s(cell_seconds: Sequence[float], slots: int, serial_s: float = 0.0) -> float:
    """Expected wall time of a run on ``slots`` parallel workers (e.g. k machines x c cores):
    the cells' stored ``wall_s`` scheduled longest first, each on the slot that frees up first
    (what Ray does with the runner's longest-first order), plus the driver's serial part
    ``serial_s`` (start-up, planning, one SQLite commit per row) that no cluster shortens.
    Never below the longest cell (the critical path) nor below ``sum / slots``."""
    import heapq

    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    free_at = [0.0] * min(slots, max(1, len(cell_seconds)))
    for seconds in sorted(cell_seconds, reverse=True):
        heapq.heappush(free_at, heapq.heappop(free_at) + float(seconds))
    return max(free_at) + float(serial_s)
