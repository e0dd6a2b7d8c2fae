"""The runner's batched path: cells of a policy that batches seeds are claimed and played together,
and their rows are the rows of one seed at a time, through the store, resumes and shared claims."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

import ca_env.bench.runner as runner
from ca_env.bench.identity import canonical_spec
from ca_env.bench.runner import Cell, evaluate_cell, evaluate_cells, run_suite
from ca_env.bench.store import ResultStore
from ca_env.bench.suite import get_suite

pytest.importorskip("torch")

V0 = get_suite("v0")
TASKS = ("flat-3x2", "bumps-h1")
#: as the runner spells it (repo-relative), so the rows and the claims below carry this name
CHECKPOINT = canonical_spec(
    str(Path(__file__).resolve().parents[1] / "baselines/learned/mppo-spaced-shield-r1.zip")
)
#: columns that differ between two evaluations of a cell by nature (when and how fast it ran)
VOLATILE = {"wall_s", "date", "git_commit", "hardware", "policy_digest"}


def _scores(rows: list[dict]) -> dict[tuple, dict]:
    """Rows by cell, without the volatile columns (the store reads task_kwargs back decoded)."""
    out = {}
    for r in rows:
        kept = {k: v for k, v in r.items() if k not in VOLATILE}
        if isinstance(kept["task_kwargs"], str):
            kept["task_kwargs"] = json.loads(kept["task_kwargs"])
        out[(r["policy"], r["task"], r["seed"])] = kept
    return out


@pytest.fixture(scope="module")
def one_seed_rows() -> dict[tuple, dict]:
    """Every cell of the checkpoint and of the five-rule file, evaluated one seed at a time."""
    cells = [Cell(p, t, s) for p in (CHECKPOINT, "five") for t in TASKS for s in V0.task(t).seeds]
    return _scores([evaluate_cell(V0, c) for c in cells])


def test_evaluate_cells_gives_the_one_seed_rows(one_seed_rows) -> None:  # noqa: ANN001
    for task in TASKS:
        for policy in (CHECKPOINT, "five", "random"):
            cells = [Cell(policy, task, s) for s in V0.task(task).seeds]
            rows = evaluate_cells(V0, cells)
            assert [(r["task"], r["seed"]) for r in rows] == [(c.task, c.seed) for c in cells]
            if policy == "random":  # sampled: one run per seed, as evaluate_cell draws it
                assert _scores(rows) == _scores([evaluate_cell(V0, c) for c in cells])
            else:
                assert _scores(rows) == {k: v for k, v in one_seed_rows.items() if k[:2] == (policy, task)}
            assert all(r["wall_s"] > 0 for r in rows)


def test_the_runner_plays_each_task_of_a_batching_policy_in_one_batch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, one_seed_rows
) -> None:  # noqa: ANN001
    calls = []
    batched = runner.evaluate_seeds

    def spy(policy, task, seeds, snapshot_every=0):  # noqa: ANN001, ANN202
        calls.append((task.name, list(seeds)))
        return batched(policy, task, seeds, snapshot_every)

    monkeypatch.setattr(runner, "evaluate_seeds", spy)
    with ResultStore(tmp_path / "results.sqlite") as store:
        counts = run_suite(V0, store, [CHECKPOINT, "five"], TASKS, workers=1, progress=False)
        rows = store.rows(V0.version)
        assert store.con.execute("SELECT COUNT(*) FROM claims").fetchone()[0] == 0
    assert counts == {"planned": 12, "skipped": 0, "evaluated": 12}
    assert sorted(calls) == sorted((t, list(V0.task(t).seeds)) for t in TASKS)  # the rule file: never
    assert _scores(rows) == one_seed_rows
    assert {r["evaluator"] for r in rows} == {"simulator", "policy-runner"}


def test_parallel_workers_give_the_same_rows(tmp_path: Path, one_seed_rows) -> None:  # noqa: ANN001
    with ResultStore(tmp_path / "results.sqlite") as store:
        counts = run_suite(V0, store, [CHECKPOINT, "five"], TASKS, workers=2, progress=False)
        assert _scores(store.rows(V0.version)) == one_seed_rows
    assert counts == {"planned": 12, "skipped": 0, "evaluated": 12}


def test_a_budget_then_the_rest_resumes_around_the_stored_seeds(tmp_path: Path, one_seed_rows) -> None:  # noqa: ANN001
    mine = {k: v for k, v in one_seed_rows.items() if k[0] == CHECKPOINT}
    with ResultStore(tmp_path / "results.sqlite") as store:
        first = run_suite(V0, store, [CHECKPOINT], TASKS, progress=False, seeds=[1])
        assert _scores(store.rows(V0.version)) == {k: v for k, v in mine.items() if k[2] == 1}
        rest = run_suite(V0, store, [CHECKPOINT], TASKS, progress=False)
        assert _scores(store.rows(V0.version)) == mine
        again = run_suite(V0, store, [CHECKPOINT], TASKS, progress=False)
    assert first == {"planned": 2, "skipped": 0, "evaluated": 2}
    assert rest == {"planned": 6, "skipped": 2, "evaluated": 4}
    assert again == {"planned": 6, "skipped": 6, "evaluated": 0}


def test_a_cell_another_run_holds_is_left_to_it_and_taken_over_when_its_lease_ends(
    tmp_path: Path, one_seed_rows
) -> None:  # noqa: ANN001
    held = (CHECKPOINT, "flat-3x2", 1)
    with ResultStore(tmp_path / "results.sqlite") as store:
        digests = {CHECKPOINT: runner.policy_digest(CHECKPOINT)}
        other = f"{socket.gethostname()}:1:feedface"  # pid 1 lives: the claim stands until its lease ends
        claimed, _ = store.claim(V0.version, [held], digests, other, 2.0, 1)
        assert claimed == [held]
        seen = []
        counts = run_suite(
            V0,
            store,
            [CHECKPOINT],
            TASKS,
            progress=False,
            poll_s=0.1,
            on_row=lambda r: seen.append(r["seed"]),
        )
        assert _scores(store.rows(V0.version)) == {
            k: v for k, v in one_seed_rows.items() if k[0] == CHECKPOINT
        }
    assert counts == {"planned": 6, "skipped": 0, "evaluated": 6}
    assert seen[-1] == 1  # the held cell came last, after its lease ran out
