"""``ca-env bench`` end to end: a killed run resumes exactly, and the HTML page works in Chromium."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ca_env.cli import main

TASKS = ["flat-3x2", "bumps-h1"]
POLICIES = ["five", "stay"]
METRICS = (
    "policy_digest",
    "suite_hash",
    "env_id",
    "task_kwargs",
    "rounds",
    "modules",
    "velocity",
    "displacement",
    "passed",
    "pass_round",
    "connected_share",
    "splits",
    "first_split_round",
    "components_final",
    "largest_final",
    "deadlock_round",
    "moves",
    "evaluator",
)

# Runs the CLI with every cell slowed down, so the test can kill it part-way.
SLOW_CLI = """
import sys, time
import ca_env.bench.runner as runner
evaluate_cell = runner.evaluate_cell
def slow(suite, cell):
    time.sleep(0.5)
    return evaluate_cell(suite, cell)
runner.evaluate_cell = slow
from ca_env.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _run_args(db: Path, workers: int = 1) -> list[str]:
    args = [
        "bench",
        "run",
        "--suite",
        "v0",
        "--db",
        str(db),
        "--tasks",
        *TASKS,
        "--workers",
        str(workers),
        "--no-report",
        "--no-progress",
    ]
    for p in POLICIES:
        args += ["--policy", p]
    return args


def _count(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True, timeout=0.2)
        try:
            return con.execute("SELECT COUNT(*) FROM results").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def _cells(db: Path) -> dict[tuple, tuple]:
    con = sqlite3.connect(db)
    rows = con.execute(f"SELECT policy, task, seed, {', '.join(METRICS)} FROM results").fetchall()
    con.close()
    keys = [r[:3] for r in rows]
    assert len(keys) == len(set(keys)), "duplicate cells"
    return {r[:3]: r[3:] for r in rows}


def test_killed_run_resumes_without_duplicates_or_gaps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    total = len(TASKS) * len(POLICIES) * 3
    killed = tmp_path / "killed.sqlite"
    script = tmp_path / "slow_cli.py"
    script.write_text(SLOW_CLI)
    proc = subprocess.Popen([sys.executable, str(script), *_run_args(killed)], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while _count(killed) < 3:
            assert proc.poll() is None, f"run ended early: {proc.stderr.read().decode()}"
            assert time.monotonic() < deadline, "no rows written in time"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    written = _count(killed)
    assert 3 <= written < total, written

    assert main(_run_args(killed, workers=2)) == 0  # resume, in parallel processes
    err = capsys.readouterr().err
    assert f"{total - written} cells evaluated, {written} already stored" in err

    fresh = tmp_path / "fresh.sqlite"
    assert main(_run_args(fresh)) == 0
    capsys.readouterr()
    assert _cells(killed) == _cells(fresh)
    assert len(_cells(fresh)) == total

    assert main(_run_args(killed)) == 0  # nothing left to do
    assert f"0 cells evaluated, {total} already stored" in capsys.readouterr().err

    assert main(["bench", "show", "--suite", "v0", "--db", str(fresh), "--json"]) == 0
    board = json.loads(capsys.readouterr().out)
    assert board["suite"] == "v0" and board["rows"] == total
    assert [r["policy"] for r in board["ranking"]] == ["five", "stay"]
    assert set(board["ranking"][0]["tasks"]) == set(TASKS)


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def test_leaderboard_page_in_headless_chromium(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium not installed (apt-get install -y chromium); .ci/run installs it")
    db, out = tmp_path / "r.sqlite", tmp_path / "board"
    args = [
        "bench",
        "run",
        "--suite",
        "v0",
        "--db",
        str(db),
        "--out",
        str(out),
        "--tasks",
        *TASKS,
        "--workers",
        "1",
        "--no-progress",
    ]
    for p in ("stay", "eight", "five"):
        args += ["--policy", p]
    assert main(args) == 0
    capsys.readouterr()
    from ca_env.bench.report import PLOTS

    for name in ("LEADERBOARD.md", "index.html", "leaderboard.json", *PLOTS):
        assert (out / name).is_file(), name
    gifs = sorted(p.name for p in (out / "gifs").iterdir())
    assert gifs == sorted([*(f"{t}.gif" for t in TASKS), "index.json"])
    from PIL import Image

    with Image.open(out / "gifs" / "flat-3x2.gif") as gif:
        assert gif.n_frames > 5 and gif.size[0] >= 8 * 3 * 3  # three panels of >= 8 px cells
    md = (out / "LEADERBOARD.md").read_text()
    assert "| 1 | eight |" not in md  # incomplete policies are ranked in parentheses
    assert "| (1) | eight |" in md and "10 * min(splits, 10)" in md

    proc = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", (out / "index.html").as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "HOME": str(tmp_path)},
    )
    dom = proc.stdout
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert 'data-sorted-by="score"' in dom, "the page's script did not run"
    rows = re.findall(r'<tr data-policy="([^"]+)"', dom)
    assert rows == ["eight", "five", "stay"]  # sorted by score, descending
    header = re.search(r"<thead>(.*?)</thead>", dom, re.S).group(1)
    assert all(t in header for t in TASKS) and "95% CI" in header
    assert re.search(r'<td data-value="[-0-9.e]+" class="ci">\[[-0-9.]+, [-0-9.]+\]</td>', dom)
    assert all(f'src="{p}"' in dom for p in PLOTS) and 'src="gifs/flat-3x2.gif"' in dom
