"""The benchmark: scoring on hand-made traces, the suite, the evaluation protocol, the store."""

from __future__ import annotations

import dataclasses
import json
import sqlite3

import numpy as np
import pytest

from ca_env.bench import scoring
from ca_env.bench.protocol import evaluate, policy_digest, resolve_policy, uses_fast_path
from ca_env.bench.report import build_board, format_table
from ca_env.bench.runner import Cell, evaluate_cell, run_suite
from ca_env.bench.scoring import Trace, measure
from ca_env.bench.store import DatabaseError, ResultStore
from ca_env.bench.suite import DEFAULT_SUITE, SUITES, Suite, get_suite, suite_hash
from ca_env.cli import main
from ca_env.core.simulator import Simulator
from ca_env.policies import RulePolicy
from ca_env.rulelang import load_rules

V0 = get_suite("v0")


def _trace(
    rounds: int, centroid, min_x=None, components=None, largest=None, modules=50, deadlock=None
) -> Trace:
    return Trace(
        start_centroid_x=4.5,
        centroid_x=np.asarray(centroid, dtype=np.float64),
        min_x=np.asarray(min_x if min_x is not None else np.zeros(rounds), dtype=np.int64),
        components=np.asarray(components if components is not None else np.ones(rounds), dtype=np.int64),
        largest=np.asarray(largest if largest is not None else np.full(rounds, modules), dtype=np.int64),
        modules=modules,
        deadlock_round=deadlock,
    )


# ---------------------------------------------------------------- scoring on known trajectories
def test_robot_that_splits_at_round_7() -> None:
    rounds = 20
    comps = np.ones(rounds, dtype=np.int64)
    comps[6:] = 2  # rounds 7..20 end in two pieces
    largest = np.full(rounds, 50)
    largest[6:] = 30
    m = measure(_trace(rounds, 4.5 + 0.1 * np.arange(1, rounds + 1), components=comps, largest=largest), None)
    assert m.first_split_round == 7
    assert m.splits == 1
    assert m.connected_share == pytest.approx(6 / 20)
    assert m.components_final == 2
    assert m.largest_final == pytest.approx(0.6)
    assert m.velocity == pytest.approx(0.1)
    # it ranks below a robot that never moves, however fast it went
    s = scoring.score_metrics(m, v_ref=0.0625, obstacle=False)
    assert s == pytest.approx(100 * 1.6 * 0.3 * 0.6 - 110)
    assert s < 0


def test_robot_that_rejoins_and_splits_again_counts_two_splits() -> None:
    comps = [1, 2, 2, 1, 1, 3, 1, 1, 1, 1]
    m = measure(_trace(10, np.full(10, 4.5), components=comps), None)
    assert (m.splits, m.first_split_round) == (2, 2)
    assert m.connected_share == pytest.approx(0.7)


def test_robot_that_never_moves() -> None:
    m = measure(_trace(100, np.full(100, 4.5), deadlock=1), pass_x=24)
    assert m.velocity == 0.0 and m.displacement == 0.0
    assert not m.passed and m.pass_round is None
    assert m.splits == 0 and m.connected_share == 1.0 and m.largest_final == 1.0
    assert m.deadlock_round == 1
    assert scoring.score_metrics(m, v_ref=0.0625, obstacle=True) == 0.0


def test_robot_that_moves_west() -> None:
    rounds = 50
    m = measure(_trace(rounds, 4.5 - 0.02 * np.arange(1, rounds + 1)), None)
    assert m.velocity == pytest.approx(-0.02)
    assert scoring.score_metrics(m, v_ref=0.0625, obstacle=False) == pytest.approx(-32.0)
    # fast westward runs are clipped at progress -1
    m = measure(_trace(rounds, 4.5 - 1.0 * np.arange(1, rounds + 1)), None)
    assert scoring.score_metrics(m, v_ref=0.0625, obstacle=False) == pytest.approx(-100.0)


def test_pass_round_is_first_round_whole_robot_is_past() -> None:
    min_x = np.array([0, 3, 10, 24, 23, 25, 26, 30])
    m = measure(_trace(8, 4.5 + np.arange(1, 9), min_x=min_x), pass_x=24)
    assert m.passed and m.pass_round == 4
    # pass score 1 - (4-1)/8 on top of clipped velocity progress 2
    assert scoring.score_metrics(m, v_ref=0.0625, obstacle=True) == pytest.approx(100 * (2 + 1 - 3 / 8))


def test_many_splits_penalty_is_capped() -> None:
    assert scoring.cell_score(0.0, 0.1, 100, 0.5, 0.5, 50, False, None) == pytest.approx(-200.0)


# ---------------------------------------------------------------- the suite
def test_suite_v0_covers_the_brief() -> None:
    from ca_env.core.terrain import parse_terrain
    from ca_env.core.world import parse_shape
    from ca_env.envs.registration import registry

    names = {t.name for t in V0.tasks}
    assert len(names) == len(V0.tasks)
    shapes = {t.shape for t in V0.tasks if t.env_id == "ca_env/Locomotion-v0"}
    assert {"3x2", "20x10"} <= shapes
    assert {f"bumps-h{h}" for h in range(1, 5)} | {"wall-h5", "wall-h10", "rough-h4", "mixed"} <= names
    assert any(parse_shape(t.shape).depth == 5 for t in V0.tasks)
    for t in V0.tasks:
        assert t.env_id in registry, t.env_id
        terrain = parse_terrain(t.resolved_terrain())  # parses (the mixed course's map is shipped)
        assert terrain.spec.startswith("map:") or terrain.spec == t.terrain_spec
        assert t.rounds > 0 and len(t.seeds) >= 1
        assert json.loads(json.dumps(t.kwargs)) == t.kwargs  # storable as JSON
        assert t.env_kwargs()["max_cycles"] == t.rounds


def test_task_records_make_their_environments() -> None:
    from ca_env.envs.registration import make

    for name in ("flat-3x2", "mixed", "layers-10x5x5"):
        task = V0.task(name)
        env = make(task.env_id, **task.env_kwargs())
        env.reset(seed=task.seeds[0])
        assert len(env.agents) == int(np.prod([int(v) for v in task.shape.split("x")]))


def test_suite_hash_changes_with_any_task() -> None:
    h = suite_hash(V0)
    assert h == V0.hash and len(h) == 16
    changed = dataclasses.replace(V0.tasks[0], seeds=(0, 1, 3))
    assert suite_hash(Suite("v0", (changed, *V0.tasks[1:]))) != h
    assert SUITES["v0"] is V0


# ---------------------------------------------------------------- the protocol
def test_five_rule_velocity_matches_cli_simulate(capsys: pytest.CaptureFixture[str]) -> None:
    task = V0.task("flat-10x5")
    seed = task.seeds[1]
    assert (
        main(
            [
                "simulate",
                "--rules",
                "five",
                "--shape",
                "10x5",
                "--rounds",
                str(task.rounds),
                "--seed",
                str(seed),
                "--json",
            ]
        )
        == 0
    )
    cli = json.loads(capsys.readouterr().out)
    row = evaluate_cell(V0, Cell("five", "flat-10x5", seed))
    assert row["velocity"] == pytest.approx(cli["velocity"], abs=1e-12)
    assert row["moves"] == cli["moves"]
    assert row["splits"] == cli["splits"] == 0


def test_round_by_round_trace_agrees_with_simulator_counters() -> None:
    """Stepping one round at a time changes nothing, and the trace's split count and
    connected share equal the kernel's own counters (five splits over bumps)."""
    task = dataclasses.replace(V0.task("bumps-h2"), kwargs={**V0.task("bumps-h2").kwargs, "max_cycles": 400})
    result = evaluate(resolve_policy("five"), task, seed=0)
    sim = Simulator(load_rules("five"), shape=task.shape, terrain=task.resolved_terrain(), seed=0)
    sim.run(task.rounds)
    s = sim.summary()
    m = result.metrics
    assert m.splits == s.splits >= 1
    assert m.first_split_round == s.disconnected_round
    assert m.connected_share == pytest.approx(s.connected_rounds / task.rounds)
    assert m.velocity == pytest.approx(s.velocity)
    assert m.largest_final == pytest.approx(s.largest_component / s.modules)
    assert m.moves == s.moves


def test_simulator_fast_path_agrees_with_policy_runner() -> None:
    """The compiled fast path and the exact executor give the same cell on one task."""
    from ca_env.policies.runner import PolicyRunner

    class SlowRules(RulePolicy):  # same rules, but act() overridden: must go through the executor
        def act(self, neighbourhoods, legal, rng):  # noqa: ANN001, ANN201
            return super().act(neighbourhoods, legal, rng)

    task = V0.task("bumps-h2")  # the whole task: the eight-rule set climbs both bumps
    fast = evaluate(resolve_policy("eight"), task, seed=task.seeds[1], snapshot_every=100)
    slow = evaluate(SlowRules("eight"), task, seed=task.seeds[1], snapshot_every=100)
    assert fast.metrics.passed
    assert (fast.evaluator, slow.evaluator) == ("simulator", "policy-runner")
    assert fast.metrics == slow.metrics
    for (p1, s1), (p2, s2) in zip(fast.snapshots, slow.snapshots, strict=True):
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(s1, s2)
    assert uses_fast_path(resolve_policy("five")) and not uses_fast_path(SlowRules("five"))
    assert PolicyRunner is not None


def test_stay_and_random_go_through_the_executor() -> None:
    task = dataclasses.replace(V0.task("flat-6x3"), kwargs={**V0.task("flat-6x3").kwargs, "max_cycles": 60})
    stay = evaluate(resolve_policy("stay"), task, seed=0)
    assert stay.evaluator == "policy-runner"
    assert stay.metrics.velocity == 0.0 and stay.metrics.splits == 0 and stay.metrics.moves == 0
    rnd1 = evaluate(resolve_policy("random"), task, seed=3).metrics
    rnd2 = evaluate(resolve_policy("random"), task, seed=3).metrics
    assert rnd1 == rnd2  # fixed seeds make even the random policy reproducible
    assert rnd1.moves > 0


def test_policy_digest_tracks_the_rule_text(tmp_path) -> None:  # noqa: ANN001
    from importlib.resources import files

    text = files("ca_env.rulesets").joinpath("five.rules").read_text()
    path = tmp_path / "mine.rules"
    path.write_text(text)
    d1 = policy_digest(str(path))
    path.write_text(text + "\n# a comment\n")
    assert policy_digest(str(path)) != d1
    assert policy_digest("five") != policy_digest("eight")


# ---------------------------------------------------------------- store and ranking
TINY_TASKS = ("flat-3x2", "bumps-h1")


def test_store_resume_and_ranking(tmp_path) -> None:  # noqa: ANN001
    db = tmp_path / "r.sqlite"
    with ResultStore(db) as store:
        counts = run_suite(V0, store, ["five", "stay"], TINY_TASKS, workers=1, progress=False)
        assert counts == {"planned": 12, "skipped": 0, "evaluated": 12}
        again = run_suite(V0, store, ["five", "stay", "eight"], TINY_TASKS, workers=1, progress=False)
        assert again == {"planned": 18, "skipped": 12, "evaluated": 6}
        rows = store.rows("v0")
    assert len(rows) == 18
    assert {r["git_commit"] for r in rows} and all(r["hardware"] and r["date"] for r in rows)
    assert {(r["env_id"], r["task"]) for r in rows} == {
        ("ca_env/Locomotion-v0", "flat-3x2"),
        ("ca_env/Obstacles-v0", "bumps-h1"),
    }
    board = build_board(V0, rows)
    order = [p.policy for p in board.policies]
    assert order == ["eight", "five", "stay"]
    by_name = {p.policy: p for p in board.policies}
    # five splits on the bumps: below stay there, however far it got
    assert by_name["five"].tasks["bumps-h1"].score < by_name["stay"].tasks["bumps-h1"].score == 0.0
    assert by_name["five"].tasks["bumps-h1"].splits >= 1
    assert not any(p.complete for p in board.policies)  # only 2 of the suite's tasks
    assert "eight" in format_table(board)
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA user_version").fetchone()[0] == 1
    assert dict(con.execute("SELECT key, value FROM meta"))["schema"] == "ca_env.bench.results"
    con.close()


def test_store_refuses_a_suite_that_changed_without_a_new_version(tmp_path) -> None:  # noqa: ANN001
    db = tmp_path / "r.sqlite"
    with ResultStore(db) as store:
        run_suite(V0, store, ["stay"], ("flat-3x2",), workers=1, progress=False)
        changed = Suite("v0", (dataclasses.replace(V0.tasks[0], seeds=(5,)), *V0.tasks[1:]))
        with pytest.raises(DatabaseError, match="changed without a new suite version"):
            run_suite(changed, store, ["stay"], ("flat-3x2",), workers=1, progress=False)


def test_unknown_task_and_policy_are_clear_errors(tmp_path, capsys) -> None:  # noqa: ANN001
    db = str(tmp_path / "r.sqlite")
    assert main(["bench", "run", "--db", db, "--tasks", "nope", "--no-report", "--no-progress"]) == 2
    assert "no task 'nope'" in capsys.readouterr().err
    assert main(["bench", "run", "--db", db, "--policy", "nosuch.rules", "--no-report", "--no-progress"]) == 2
    assert "nosuch.rules" in capsys.readouterr().err
    assert main(["bench", "run", "--db", db, "--suite", "v9"]) == 2
    assert "unknown suite 'v9'" in capsys.readouterr().err
    assert main(["bench", "show", "--db", str(tmp_path / "missing.sqlite")]) == 2
    assert "no results database" in capsys.readouterr().err


def _foreign_sqlite(path) -> None:  # noqa: ANN001
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE results (x INTEGER)")
    con.execute("INSERT INTO results VALUES (1)")
    con.commit()
    con.close()


def _our_db_with_bad_version(path) -> None:  # noqa: ANN001
    ResultStore(path).close()
    con = sqlite3.connect(path)
    con.execute("PRAGMA user_version = 99")
    con.commit()
    con.close()


def _truncated_db(path) -> None:  # noqa: ANN001
    with ResultStore(path) as store:
        run_suite(V0, store, ["stay"], ("flat-3x2",), workers=1, progress=False)
    data = bytearray(path.read_bytes())
    data[100:] = b"\xff" * (len(data) - 100)  # keep the header, wreck every page
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p.write_bytes(b"this is not a database\n" * 50), "not an SQLite database"),
        (lambda p: p.write_bytes(b""), "not an SQLite database"),
        (_foreign_sqlite, "another application"),
        (_our_db_with_bad_version, "schema version 99"),
        (_truncated_db, "corrupt"),
    ],
    ids=["text", "empty", "foreign-sqlite", "other-version", "corrupt-pages"],
)
def test_corrupt_or_foreign_database_is_refused_and_left_untouched(tmp_path, capsys, make, message) -> None:  # noqa: ANN001
    path = tmp_path / "results.sqlite"
    make(path)
    before = path.read_bytes()
    for argv in (
        [
            "bench",
            "run",
            "--db",
            str(path),
            "--policy",
            "stay",
            "--tasks",
            "flat-3x2",
            "--no-report",
            "--no-progress",
        ],
        ["bench", "show", "--db", str(path)],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("ca-env: error: ") and message in err and "left untouched" in err
        assert len(err.strip().splitlines()) == 1
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.sqlite"]  # no journal left behind


def test_committed_leaderboard_is_small_and_of_the_current_suite() -> None:
    from pathlib import Path

    board_dir = Path(__file__).resolve().parents[1] / "leaderboard"
    if not (board_dir / "results.sqlite").exists():
        pytest.skip("no committed leaderboard/results.sqlite")
    size = sum(p.stat().st_size for p in board_dir.rglob("*") if p.is_file())
    assert size < 8 * 2**20, f"leaderboard/ holds {size} bytes"
    v1, current = get_suite("v1"), get_suite(DEFAULT_SUITE)
    with ResultStore(board_dir / "results.sqlite", readonly=True) as store:
        store.check_suite(V0.version, V0.hash)  # no stale v0 rows from an edited task
        store.check_suite(v1.version, v1.hash)
        store.check_suite(current.version, current.hash)
        assert len(store.rows("v0")) > 0 and len(store.rows("v1")) > 0  # older suites stay readable
        rows = store.rows(current.version)
    board = json.loads((board_dir / "leaderboard.json").read_text())
    assert board["suite_hash"] == current.hash and board["rows"] == len(rows)
