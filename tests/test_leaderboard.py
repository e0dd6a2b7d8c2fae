"""Leaderboard v1: suite v1, intervals (by hand and against rliable), one entry per policy, the
JSON contract, the README figures against the committed board, and a clean `make run`."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ca_env.bench import scoring
from ca_env.bench.identity import canonical_spec, policy_identity
from ca_env.bench.report import DOC_BLOCKS, build_board, doc_block, read_doc_blocks
from ca_env.bench.store import COLUMNS
from ca_env.bench.suite import get_suite
from ca_env.cli import main

REPO = Path(__file__).resolve().parents[1]
V1 = get_suite("v1")
V2 = get_suite("v2")
SPACED = "baselines/learned/mppo-spaced-shield-r1"


# ---------------------------------------------------------------- suite v1
def test_suite_v1_extends_v0_with_ten_seeds_a_task() -> None:
    from ca_env.core.terrain import parse_terrain
    from ca_env.core.world import parse_shape

    v0 = get_suite("v0")
    assert v0.hash == "ef44920d8af28666"  # v0 unchanged
    assert V1.hash == "6666ed87114b8954"  # pinned: a change needs suite v2
    for t in v0.tasks:
        assert V1.task(t.name).kwargs == t.kwargs and V1.task(t.name).pass_x == t.pass_x
    assert all(len(t.seeds) >= 10 for t in V1.tasks)
    assert len({len(t.seeds) for t in V1.tasks}) == 1  # a (seeds, tasks) matrix per policy
    modules = {t.name: parse_shape(t.shape).modules for t in V1.tasks}
    assert modules["flat-40x20"] == 800 and max(modules.values()) >= 1000
    assert V1.task("bumps-40x20-h10").shape == "40x20"
    depths = {
        int(t.terrain_spec.split("d=")[1].split(",")[0]) for t in V1.tasks if t.name.startswith("pits-d")
    }
    assert depths == {1, 2, 3, 4}  # up to h-1 for the 10x5 robot
    assert any(t.terrain_spec.startswith("stairs") for t in V1.tasks)
    assert sum(parse_shape(t.shape).depth > 1 for t in V1.tasks) >= 3
    for t in V1.tasks:
        parse_terrain(t.resolved_terrain())


# ---------------------------------------------------------------- statistics
def test_stratified_interval_by_hand() -> None:
    # task A runs {0, 1}, task B runs {5, 5}. A resample keeps two runs of each task: A gives
    # (0,0) 1/4, (0,1)/(1,0) 1/2, (1,1) 1/4, B always (5,5). Pooled IQM (drop 1 of 4 at each
    # end): (0,0,5,5) -> 2.5, (0,1,5,5) -> 3, (1,1,5,5) -> 3. So 2.5 with probability 1/4:
    # the 2.5th percentile is 2.5, the 97.5th is 3. Mean: 2.5 / 2.75 / 3 -> [2.5, 3.0].
    runs = [np.array([0.0, 1.0]), np.array([5.0, 5.0])]
    point, ci = scoring.interval_estimate(runs, "iqm", reps=4000)
    assert point == 3.0 and ci == (2.5, 3.0)
    point, ci = scoring.interval_estimate(runs, "mean", reps=4000)
    assert point == 2.75 and ci == (2.5, 3.0)
    # unstratified, the pooled runs {0, 1, 5, 5} would reach an IQM of 0 or 5: stratification keeps B's
    reps = scoring.bootstrap_replicates(runs, "iqm", reps=4000)
    assert set(np.unique(reps)) == {2.5, 3.0}
    assert scoring.trim_mean(np.array([9.0, 1.0, 2.0, 3.0, -7.0])) == pytest.approx(2.0)


def test_probability_of_improvement_by_hand() -> None:
    x = np.array([[1.0, 0.0], [3.0, 0.0]])  # (runs, tasks)
    y = np.array([[2.0, 0.0], [2.0, 0.0]])
    # task 0: pairs (1,2) (1,2) (3,2) (3,2) -> 1/2; task 1: all ties -> 1/2
    assert scoring.probability_of_improvement(x, y) == 0.5
    assert scoring.probability_of_improvement(x + 10, y) == 1.0


def test_intervals_agree_with_rliable() -> None:
    try:
        from rliable import library as rly
        from rliable import metrics
    except Exception as exc:  # noqa: BLE001 - rliable's arch breaks with pandas 3 at import
        pytest.skip(f"rliable not importable here: {exc}")
    rng = np.random.default_rng(3)
    scores = rng.normal(size=(10, 6)) * rng.uniform(0.5, 2, size=6)
    assert scoring.iqm(scores) == pytest.approx(metrics.aggregate_iqm(scores), abs=1e-12)
    _, ci = scoring.interval_estimate(list(scores.T), "iqm", reps=5000)
    _, theirs = rly.get_interval_estimates(
        {"p": scores}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=5000
    )
    assert np.allclose(ci, theirs["p"].ravel(), atol=0.05)
    other = rng.normal(size=(10, 6))
    assert scoring.probability_of_improvement(scores, other) == pytest.approx(
        metrics.probability_of_improvement(scores, other)
    )


# ---------------------------------------------------------------- one entry per policy
def test_identity_is_name_and_content_not_path(tmp_path: Path) -> None:
    rel = f"{SPACED}.rules"
    assert canonical_spec(str(REPO / rel)) == rel  # an absolute path is the same runner spec
    assert canonical_spec("five") == "five"
    rules, ckpt = policy_identity(rel), policy_identity(f"{SPACED}.zip")
    assert rules.key == ckpt.key and (rules.runner, ckpt.runner) == ("rules", "checkpoint")
    assert rules.name == "mppo-spaced-shield-r1"
    assert policy_identity("rules/five.rules").key == policy_identity("five").key
    copy = tmp_path / "mine.rules"
    shutil.copyfile(REPO / "rules" / "five.rules", copy)
    assert policy_identity(str(copy)).content == policy_identity("five").content
    assert policy_identity(str(copy)).name == "mine"
    assert canonical_spec(str(copy)) == str(copy.resolve())


def _row(policy: str, task: str, seed: int, **metrics: object) -> dict:
    t = V1.task(task)
    row = dict.fromkeys(COLUMNS, 0)
    row.update(
        policy=policy,
        policy_digest="d" * 16,
        suite="v1",
        suite_hash=V1.hash,
        task=task,
        env_id=t.env_id,
        task_kwargs=t.kwargs,
        seed=seed,
        rounds=t.rounds,
        modules=6,
        velocity=0.1,
        displacement=0.1 * t.rounds,
        passed=0,
        pass_round=None,
        connected_share=1.0,
        first_split_round=None,
        largest_final=1.0,
        deadlock_round=None,
        evaluator="simulator",
        scheduler="round-robin",
        git_commit="x",
        hardware="y",
        date="2026-01-01T00:00:00+00:00",
    )
    row.update(metrics)
    return row


def test_checkpoint_and_its_rule_file_are_one_entry_with_a_row_check() -> None:
    rows = [_row(f"{SPACED}.rules", "flat-3x2", s, velocity=0.05 * (s + 1)) for s in range(10)]
    rows += [
        _row(f"{SPACED}.zip", "flat-3x2", s, velocity=0.05 * (s + 1), evaluator="policy-runner")
        for s in (0, 1)
    ]
    rows += [_row("five", "flat-3x2", s) for s in range(10)]
    board = build_board(V1, rows)
    assert [p.policy for p in board.policies].count("mppo-spaced-shield-r1") == 1
    p = next(p for p in board.policies if p.policy == "mppo-spaced-shield-r1")
    assert p.runners == {"checkpoint": f"{SPACED}.zip", "rules": f"{SPACED}.rules"}
    assert p.runners_agree is True and p.runners_compared == 2 and p.tasks["flat-3x2"].seeds == 10
    rows[10]["splits"] = 1  # the checkpoint's runner disagrees on one cell
    p = next(p for p in build_board(V1, rows).policies if p.policy == "mppo-spaced-shield-r1")
    assert p.runners_agree is False and p.runners_disagree == ["flat-3x2/0"]


def test_board_json_has_intervals_and_per_seed_values(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from ca_env.bench.store import ResultStore

    db = tmp_path / "r.sqlite"
    with ResultStore(db) as store:
        for policy in ("five", "stay"):
            for s in V1.task("flat-3x2").seeds:
                row = _row(policy, "flat-3x2", s, velocity=0.0 if policy == "stay" else 0.2 + 0.001 * s)
                row["task_kwargs"] = json.dumps(row["task_kwargs"])
                store.write(row)
    assert main(["bench", "show", "--suite", "v1", "--db", str(db), "--json"]) == 0
    board = json.loads(capsys.readouterr().out)
    top = board["ranking"][0]
    assert top["policy"] == "five" and {"score", "ci95", "iqm", "runs"} <= set(top)
    assert top["runs"] == 10 and top["ci95"][0] <= top["score"] <= top["ci95"][1]
    assert top["score"] == pytest.approx(100 * top["iqm"])
    task = top["tasks"]["flat-3x2"]
    assert {"mean", "ci95", "per_seed"} <= set(task)
    assert [s["seed"] for s in task["per_seed"]] == list(range(10))
    assert task["ci95"][0] <= task["mean"] <= task["ci95"][1]
    assert main(["bench", "show", "--suite", "v1", "--db", str(db)]) == 0
    text = capsys.readouterr().out
    assert "95% CI" in text and "(1)  five" in text


# ---------------------------------------------------------------- the committed board and the READMEs
def _committed_board() -> dict:
    path = REPO / "leaderboard" / "leaderboard.json"
    if not path.is_file():
        pytest.skip("no committed leaderboard")
    return json.loads(path.read_text())


def test_readme_figures_come_from_the_committed_leaderboard() -> None:
    board = _committed_board()
    assert board["suite"] == "v2" and board["suite_hash"] == V2.hash
    found = {}
    for doc in ("README.md", "baselines/README.md"):
        blocks = read_doc_blocks((REPO / doc).read_text())
        for name, body in blocks.items():
            assert body == doc_block(board, name), f"{doc}: block {name} differs from leaderboard.json"
            found[name] = doc
    assert set(found) == set(DOC_BLOCKS)


def test_every_stored_failed_run_scores_below_stay() -> None:
    """On every v2 row of the committed database: a run that split or ended a round airborne
    scores below what `stay` scores on that task (0), whatever it gained; stay's own rows are 0."""
    from ca_env.bench.store import ResultStore

    path = REPO / "leaderboard" / "results.sqlite"
    if not path.is_file():
        pytest.skip("no committed results")
    with ResultStore(path, readonly=True) as store:
        rows = store.rows("v2")
    assert rows, "the committed database holds no suite v2 rows"
    failed = 0
    for r in rows:
        task = V2.task(r["task"])
        score = scoring.run_score(r, task)
        if scoring.failed(r):
            failed += 1
            assert score < 0.0, (r["policy"], r["task"], r["seed"])
        if r["policy"] == "stay":
            assert score == 0.0
    assert failed > 0


def test_committed_board_shows_each_policy_once_and_its_runners_agree() -> None:
    board = _committed_board()
    names = [r["policy"] for r in board["ranking"]]
    assert len(names) == len(set(names)) and not any("/" in n for n in names)
    spaced = next(r for r in board["ranking"] if r["policy"] == "mppo-spaced-shield-r1")
    assert set(spaced["runners"]) == {"rules", "checkpoint"}
    assert spaced["runners_agree"] is True and spaced["runners_compared"] > 0


def test_make_run_writes_only_under_out() -> None:
    if shutil.which("make") is None:
        pytest.skip("no make")
    lines = subprocess.run(
        ["make", "-n", "run", "STAMP=Makefile"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    commands = [line for line in lines if "ca-env bench" in line]
    assert commands
    for line in commands:
        words = line.split()
        for flag in ("--db", "--out"):
            if flag in words:
                assert words[words.index(flag) + 1].startswith("out/"), line
        assert "--docs" not in words
    import ca_env.bench.cli as cli

    assert cli.DEFAULT_DB.startswith("out/") and cli.DEFAULT_OUT.startswith("out/")
    ignored = subprocess.run(["git", "check-ignore", "-q", "out/leaderboard/x"], cwd=REPO)
    assert ignored.returncode == 0
