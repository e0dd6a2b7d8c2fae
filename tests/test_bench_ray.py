"""The benchmark on Ray: same rows as the process backend, no row lost to a dying worker, and a
cell that keeps failing is recorded with its error (and retried by the next run)."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import pytest

pytest.importorskip("ray")

from ca_env.bench.runner import Cell, evaluate_cell, run_suite  # noqa: E402
from ca_env.bench.store import ResultStore  # noqa: E402
from ca_env.bench.suite import get_suite  # noqa: E402
from ca_env.cli import main  # noqa: E402

V0 = get_suite("v0")
TASKS = ("flat-3x2", "flat-6x3")
POLICIES = ["five", "random"]  # the compiled Simulator path and the PolicyRunner path
#: columns that differ between two runs of the same cell by nature (when and how fast it ran)
VOLATILE = {"wall_s", "date"}


def _scores(store: ResultStore) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in VOLATILE} for row in store.rows(V0.version)]


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_ray_gives_the_same_rows_as_the_process_backend(local_ray, tmp_path: Path) -> None:
    with ResultStore(tmp_path / "process.sqlite") as store:
        counts = run_suite(V0, store, POLICIES, TASKS, workers=2, progress=False)
        expected = _scores(store)
    assert counts == {"planned": 12, "skipped": 0, "evaluated": 12}
    with ResultStore(tmp_path / "ray.sqlite") as store:
        counts = run_suite(V0, store, POLICIES, TASKS, backend="ray", progress=False)
        got = _scores(store)
        assert store.failures() == []
        again = run_suite(V0, store, POLICIES, TASKS, backend="ray", progress=False)  # resume: all stored
    assert counts == {"planned": 12, "skipped": 0, "evaluated": 12, "failed": 0}
    assert again == {"planned": 12, "skipped": 12, "evaluated": 0, "failed": 0}
    assert len(got) == 12 and got == expected
    assert {r["evaluator"] for r in got} == {"simulator", "policy-runner"}
    assert len({r["velocity"] for r in got}) > 1  # real, differing scores


def test_a_worker_killed_mid_run_loses_no_row(local_ray, tmp_path: Path) -> None:
    marker = tmp_path / "crashed-once"
    victim = Cell("five", "flat-6x3", 1)

    def crash_once(suite, cell):  # runs in a Ray worker; pickled by value
        if cell == victim and not marker.exists():
            marker.touch()
            os._exit(1)  # the worker process dies without a word
        return evaluate_cell(suite, cell)

    with ResultStore(tmp_path / "ray.sqlite") as store:
        counts = run_suite(V0, store, ["five"], TASKS, backend="ray", progress=False, cell_fn=crash_once)
        rows = store.rows(V0.version)
        assert store.failures() == []
    assert marker.exists(), "the crashing cell never ran"
    assert counts == {"planned": 6, "skipped": 0, "evaluated": 6, "failed": 0}
    assert sorted((r["task"], r["seed"]) for r in rows) == sorted((t, s) for t in TASKS for s in (0, 1, 2))
    reference = evaluate_cell(V0, victim)
    row = next(r for r in rows if (r["task"], r["seed"]) == ("flat-6x3", 1))
    assert row["velocity"] == reference["velocity"] and row["moves"] == reference["moves"]


def test_a_cell_failing_every_retry_is_recorded_then_retried_by_the_next_run(
    local_ray, tmp_path: Path
) -> None:
    victim = Cell("five", "flat-3x2", 2)
    attempts = tmp_path / "attempts"
    attempts.mkdir()

    def always_fails(suite, cell):
        if cell == victim:
            (attempts / str(len(list(attempts.iterdir())))).touch()
            raise ValueError("cell exploded on purpose")
        return evaluate_cell(suite, cell)

    db = tmp_path / "ray.sqlite"
    with ResultStore(db) as store:
        counts = run_suite(
            V0,
            store,
            ["five"],
            ("flat-3x2",),
            backend="ray",
            max_retries=1,
            progress=False,
            cell_fn=always_fails,
        )
        failures = store.failures(V0.version)
        assert len(store.rows(V0.version)) == 2
    assert counts == {"planned": 3, "skipped": 0, "evaluated": 2, "failed": 1}
    assert len(list(attempts.iterdir())) == 2  # first attempt + one retry
    assert len(failures) == 1
    f = failures[0]
    assert (f["policy"], f["task"], f["seed"], f["attempts"], f["backend"]) == (
        "five",
        "flat-3x2",
        2,
        2,
        "ray",
    )
    assert "cell exploded on purpose" in f["error"] and f["suite_hash"] == V0.hash
    # the next run plans the failed cell again; its row replaces the failure
    with ResultStore(db) as store:
        counts = run_suite(V0, store, ["five"], ("flat-3x2",), backend="ray", progress=False)
        assert counts == {"planned": 3, "skipped": 2, "evaluated": 1, "failed": 0}
        assert store.failures() == [] and len(store.rows(V0.version)) == 3


def test_failures_table_joins_an_older_file_without_a_schema_bump(tmp_path: Path) -> None:
    db = tmp_path / "old.sqlite"
    ResultStore(db).close()
    con = sqlite3.connect(db)
    with con:
        con.execute("DROP TABLE failures")  # a file written before the table existed
    con.close()
    with ResultStore(db, readonly=True) as store:
        assert store.failures() == []  # read-only: nothing written
    with ResultStore(db) as store:  # read-write: the table is added, the version stays 1
        assert store.failures() == []
        assert store.con.execute("PRAGMA user_version").fetchone()[0] == 1


def test_cli_backend_flags(local_ray, tmp_path: Path, capsys) -> None:
    db = tmp_path / "cli.sqlite"
    args = ["bench", "run", "--suite", "v0", "--tasks", "flat-3x2", "--policy", "eight", "--db", str(db)]
    assert main([*args, "--backend", "ray", "--no-report", "--no-progress"]) == 0
    assert "ray local" in capsys.readouterr().err
    with ResultStore(db, readonly=True) as store:
        assert len(store.rows(V0.version)) == 3
    assert main([*args, "--address", "auto", "--no-report"]) == 2
    assert "--address needs --backend ray" in capsys.readouterr().err


def test_projected_wall_is_bounded_by_the_critical_path_and_the_even_share() -> None:
    from ca_env.bench.ray_backend import projected_wall_s

    cells = [30.0, 10.0, 10.0, 10.0, 5.0, 5.0]
    assert projected_wall_s(cells, 1) == pytest.approx(70.0)
    assert projected_wall_s(cells, 2) == pytest.approx(35.0)  # 30+5 | 10+10+10+5
    assert projected_wall_s(cells, 100, serial_s=4.0) == pytest.approx(34.0)  # longest cell + driver
    with pytest.raises(ValueError, match="slots"):
        projected_wall_s(cells, 0)
