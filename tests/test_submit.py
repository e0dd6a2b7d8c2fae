"""``ca-env bench submit`` and ``ca-env bench merge``: every kind of policy reaches the board, the
rank printed is the board's, and merging refuses conflicting rows by name."""

from __future__ import annotations

import json
import shutil
import sqlite3
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ca_env.bench.protocol import evaluate, resolve_policy
from ca_env.bench.report import build_board
from ca_env.bench.runner import run_suite
from ca_env.bench.store import ResultStore
from ca_env.bench.submit import PolicyOptions, SubmitError, merge, observation_layout, prepare_policy
from ca_env.bench.suite import get_suite
from ca_env.cli import main

REPO = Path(__file__).resolve().parents[1]
SUITE = get_suite("v0")
TASK = "flat-3x2"


def _db(path: Path, policies: list[str]) -> Path:
    with ResultStore(path) as store:
        run_suite(SUITE, store, policies, [TASK], workers=1, progress=False)
    return path


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small board of two reference policies on one task of suite v0."""
    return _db(tmp_path_factory.mktemp("board") / "board.sqlite", ["five", "stay"])


def test_submit_prints_the_boards_own_rank_score_and_interval(
    board: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rules = tmp_path / "mine.rules"
    shutil.copyfile(REPO / "rules" / "eight.rules", rules)
    out = tmp_path / "sub"
    code, text, err = _cli(
        capsys, "bench", "submit", str(rules), "--suite", "v0", "--tasks", TASK, "--board", str(board),
        "--out", str(out), "--workers", "1", "--no-progress",
    )  # fmt: skip
    assert code == 0, err
    with ResultStore(out / "results.sqlite", readonly=True) as store:
        ranked = build_board(SUITE, store.rows("v0")).policies
    names = [p.policy for p in ranked]
    assert set(names) == {"five", "stay", "mine"}
    mine = ranked[names.index("mine")]
    line = [ln for ln in text.splitlines() if ln.startswith("mine (")][0]
    assert f"rank {names.index('mine') + 1} of 3" in line
    assert f"score {mine.score:.1f}, 95% interval [{mine.ci95[0]:.1f}, {mine.ci95[1]:.1f}]" in line
    assert "(a budget" in line  # one task of fourteen
    assert (out / "LEADERBOARD.md").is_file() and json.loads((out / "leaderboard.json").read_text())[
        "ranking"
    ]
    with ResultStore(board, readonly=True) as store:  # the seed board itself is left as it was
        assert {r["policy"] for r in store.rows()} == {"five", "stay"}


def test_submit_refuses_what_it_cannot_load_in_one_line(
    board: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _cli(capsys, "bench", "submit", str(tmp_path / "nope.zip"), "--board", str(board))
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "no such file" in err


def test_a_callable_policy_is_evaluated_like_what_it_returns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "my_policies.py").write_text(
        "import numpy as np\n"
        "from ca_env.policies import make_policy\n"
        "def five():\n    return make_policy('five')\n"
        "def still(neighbourhoods, legal):\n    return np.zeros(len(legal), dtype=np.int64)\n",
        encoding="utf-8",
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    task = SUITE.task(TASK)
    for spec, same_as in (("my_policies:five", "five"), ("my_policies:still", "stay")):
        assert prepare_policy(spec, tmp_path) == spec
        got = evaluate(resolve_policy(spec), task, 1).metrics
        want = evaluate(resolve_policy(same_as), task, 1).metrics
        assert (got.velocity, got.moves, got.displacement) == (want.velocity, want.moves, want.displacement)
    sys.modules.pop("my_policies", None)


def _plain_copy(src: Path, dest: Path) -> Path:
    """``src`` without its ca_env.json member: what SB3's ``model.save()`` writes."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w") as zout:
        for item in zin.infolist():
            if item.filename != "ca_env.json":
                zout.writestr(item, zin.read(item.filename))
    return dest


def test_a_plain_sb3_zip_gets_its_layout_from_the_zip_and_plays_as_the_original(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    original = REPO / "baselines" / "learned" / "mppo-sync-shield-r1.zip"
    meta = json.loads(zipfile.ZipFile(original).read("ca_env.json"))
    plain = _plain_copy(original, tmp_path / "plain.zip")
    assert observation_layout(plain) == (
        meta["env_kwargs"]["obs_range"],
        meta["env_kwargs"].get("num_states", 1),
    )
    with pytest.raises(ValueError, match="no ca_env.json inside"):
        resolve_policy(str(plain))  # as it is, the loaders refuse it
    options = PolicyOptions(shield=meta["shield"], deterministic=meta["deterministic"])  # the flags
    spec = prepare_policy(str(plain), tmp_path / "out", options)
    assert Path(spec).parent == tmp_path / "out" / "policies"
    task = SUITE.task(TASK)
    got = evaluate(resolve_policy(spec), task, 0).metrics
    want = evaluate(resolve_policy(str(original)), task, 0).metrics
    assert got == want


def test_a_cleanrl_state_dict_with_its_network_json_is_the_network(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from torch import nn

    from ca_env.core.geometry import NUM_ACTIONS
    from ca_env.core.observe import one_hot

    torch.manual_seed(0)

    class Agent(nn.Module):  # the layout of tutorials/cleanrl_parallel_env.py
        def __init__(self) -> None:
            super().__init__()
            self.actor = nn.Sequential(nn.Linear(27, 16), nn.Tanh(), nn.Linear(16, NUM_ACTIONS))
            self.critic = nn.Sequential(nn.Linear(27, 16), nn.Tanh(), nn.Linear(16, 1))

    agent = Agent()
    torch.save(agent.state_dict(), tmp_path / "agent.pt")
    desc = {"prefix": "actor.", "activation": "tanh", "env_kwargs": {"obs_range": 1}, "shield": "none"}
    (tmp_path / "agent.json").write_text(json.dumps(desc), encoding="utf-8")
    spec = prepare_policy(str(tmp_path / "agent.pt"), tmp_path / "out")
    policy = resolve_policy(spec)
    rng = np.random.default_rng(0)
    windows = rng.integers(0, 3, size=(64, 3, 3)).astype(np.uint8)
    windows[:, 1, 1] = 2  # the module itself
    legal = rng.integers(0, 512, size=64).astype(np.int64) | 1  # staying is always legal
    moves = policy.act(windows, legal, rng).moves
    with torch.no_grad():
        logits = agent.actor(torch.from_numpy(one_hot(windows, 1).reshape(64, -1).astype(np.float32))).numpy()
    allowed = (legal[:, None] >> np.arange(NUM_ACTIONS)) & 1
    assert (moves == np.where(allowed == 1, logits, -np.inf).argmax(axis=1)).all()
    (tmp_path / "agent.json").write_text(json.dumps({**desc, "activation": "relu"}), encoding="utf-8")
    with pytest.raises(SubmitError, match="activation 'relu'"):
        prepare_policy(str(tmp_path / "agent.pt"), tmp_path / "out")


def test_merge_adds_new_rows_skips_identical_ones_and_refuses_conflicts_by_name(tmp_path: Path) -> None:
    a = _db(tmp_path / "a.sqlite", ["five"])
    b = _db(tmp_path / "b.sqlite", ["stay"])
    target = tmp_path / "all.sqlite"
    assert merge(target, [a, b]) == {"added": 6, "present": 0}
    assert merge(target, [a, b]) == {"added": 0, "present": 6}  # identity by content: idempotent
    bad = tmp_path / "bad.sqlite"
    shutil.copyfile(a, bad)
    with sqlite3.connect(bad) as con:
        con.execute("UPDATE results SET velocity = velocity + 1 WHERE seed = (SELECT MIN(seed) FROM results)")
    seed = min(SUITE.task(TASK).seeds)
    with pytest.raises(SubmitError, match=rf"1 conflicting rows, nothing merged: five v0/{TASK} seed {seed}"):
        merge(target, [bad])
    with pytest.raises(SubmitError, match="conflicting rows"):
        merge(tmp_path / "fresh.sqlite", [a, bad])  # two sources that disagree
    with ResultStore(target, readonly=True) as store:
        assert len(store.rows()) == 6


def test_merge_cli_one_line_on_conflict(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _db(tmp_path / "a.sqlite", ["stay"])
    bad = tmp_path / "bad.sqlite"
    shutil.copyfile(a, bad)
    with sqlite3.connect(bad) as con:
        con.execute("UPDATE results SET moves = moves + 1")
    code, out, _ = _cli(capsys, "bench", "merge", str(a), "--db", str(tmp_path / "m.sqlite"))
    assert code == 0 and "3 rows added" in out
    code, out, err = _cli(capsys, "bench", "merge", str(bad), "--db", str(tmp_path / "m.sqlite"))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "stay v0/flat-3x2 seed" in err
