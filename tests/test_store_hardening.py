"""The results store under damage and concurrency: a damaged schema is refused in one line and
left untouched, concurrent first runs create one database, concurrent runs share the cells, and
pool workers end with their run."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ca_env.bench.runner import run_suite
from ca_env.bench.store import ResultStore
from ca_env.bench.suite import get_suite
from ca_env.cli import main

V0 = get_suite("v0")
CMDS = (
    [
        "bench",
        "run",
        "--policy",
        "stay",
        "--tasks",
        "flat-3x2",
        "--no-report",
        "--no-progress",
        "--workers",
        "1",
    ],
    ["bench", "show"],
    ["bench", "report", "--no-gifs"],
)


def _db_with_rows(path: Path) -> None:
    with ResultStore(path) as store:
        run_suite(V0, store, ["stay"], ("flat-3x2",), workers=1, progress=False)


def _sql(*statements: str):  # noqa: ANN202
    def damage(path: Path) -> None:
        _db_with_rows(path)
        con = sqlite3.connect(path)
        for st in statements:
            con.execute(st)
        con.commit()
        con.close()

    return damage


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_sql("DROP TABLE results"), "no table 'results'"),
        (_sql("DROP TABLE meta"), "no table 'meta'"),
        (_sql("ALTER TABLE results DROP COLUMN velocity"), "no column 'velocity'"),
        (
            _sql("UPDATE results SET velocity = 'fast' WHERE seed = 0"),
            "holds text 'fast' in REAL column 'velocity'",
        ),
        (_sql("UPDATE results SET seed = 'zero' WHERE seed = 0"), "INTEGER column 'seed'"),
        (_sql("UPDATE results SET pass_round = 'x'"), "column 'pass_round'"),
        (_sql("UPDATE results SET task_kwargs = '{broken'"), "not JSON"),
        (
            _sql(
                "ALTER TABLE results RENAME TO r_old",
                "CREATE TABLE results AS SELECT * FROM r_old",  # loses the declared types
                "DROP TABLE r_old",
            ),
            "declared",
        ),
    ],
    ids=[
        "no-results",
        "no-meta",
        "no-column",
        "text-in-real",
        "text-in-int",
        "text-in-nullable",
        "bad-json",
        "types",
    ],
)
def test_damaged_schema_is_refused_in_one_line_and_left_untouched(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    damage,
    message: str,  # noqa: ANN001
) -> None:
    db = tmp_path / "results.sqlite"
    damage(db)
    before = db.read_bytes()
    for argv in CMDS:
        argv = [*argv, "--db", str(db)]
        if argv[1] in ("run", "report"):
            argv += ["--out", str(tmp_path / "board")]
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("ca-env: error: ") and message in err and "left untouched" in err, err
        assert len(err.strip().splitlines()) == 1, err
    assert db.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.sqlite"]


CREATE = """
import sys, time
from ca_env.bench.store import ResultStore
t = float(sys.argv[2])
while time.time() < t:
    pass
ResultStore(sys.argv[1]).close()
"""


def test_concurrent_first_runs_create_one_database(tmp_path: Path) -> None:
    script = tmp_path / "create.py"
    script.write_text(CREATE)
    for trial in range(4):
        db = tmp_path / f"db{trial}" / "results.sqlite"
        start = time.time() + 3.0  # every process is imported and spinning by then
        procs = [
            subprocess.Popen([sys.executable, str(script), str(db), str(start)], stderr=subprocess.PIPE)
            for _ in range(4)
        ]
        for proc in procs:
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 0, err.decode()
        with ResultStore(db, readonly=True) as store:
            assert store.rows() == []
        assert sorted(p.name for p in db.parent.iterdir()) == ["results.sqlite"]  # no temp file left


def _slow_cell(suite, cell):  # noqa: ANN001, ANN202
    from ca_env.bench.runner import evaluate_cell

    time.sleep(0.3)
    return evaluate_cell(suite, cell)


RUN = """
import json, sys, time
sys.path.insert(0, {tests!r})
from test_store_hardening import _slow_cell, V0
from ca_env.bench.runner import run_suite
from ca_env.bench.store import ResultStore

if __name__ == "__main__":
    t = float(sys.argv[2])
    while time.time() < t:
        time.sleep(0.01)
    with ResultStore(sys.argv[1]) as store:
        counts = run_suite(V0, store, ["five", "stay"], ["flat-3x2", "bumps-h1"], workers=int(sys.argv[3]),
                           progress=False, cell_fn=_slow_cell, poll_s=0.1)
    print(json.dumps(counts))
"""


def test_concurrent_runs_share_the_cells(tmp_path: Path) -> None:
    import json

    script = tmp_path / "run.py"
    script.write_text(RUN.format(tests=str(Path(__file__).parent)))
    db = tmp_path / "results.sqlite"
    start = time.time() + 4.0
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(db), str(start), "1"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for _ in range(2)
    ]
    counts = []
    for proc in procs:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err.decode()
        counts.append(json.loads(out.decode().strip().splitlines()[-1]))
    total = 2 * 2 * 3
    assert sum(c["evaluated"] for c in counts) == total, counts  # each cell evaluated once
    assert all(c["evaluated"] > 0 for c in counts), counts  # both did some of the work
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*), COUNT(DISTINCT policy || task || seed) FROM results").fetchone() == (
        total,
        total,
    )
    assert con.execute("SELECT COUNT(*) FROM claims").fetchone()[0] == 0
    con.close()


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


SLOW_RUN = """
import sys, time
sys.path.insert(0, {tests!r})
from ca_env.bench.runner import run_suite
from ca_env.bench.store import ResultStore
from test_store_hardening import V0

def very_slow(suite, cell):
    time.sleep(120)

if __name__ == "__main__":
    with ResultStore(sys.argv[1]) as store:
        run_suite(V0, store, ["five", "stay"], ["flat-3x2"], workers=2, progress=False, cell_fn=very_slow)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_end_with_a_killed_run(tmp_path: Path) -> None:
    (tmp_path / "slow.py").write_text(SLOW_RUN.format(tests=str(Path(__file__).parent)))
    proc = subprocess.Popen([sys.executable, str(tmp_path / "slow.py"), str(tmp_path / "r.sqlite")])
    try:
        deadline = time.monotonic() + 120
        workers: list[int] = []
        while len(workers) < 2:  # the resource tracker is a child too: wait for two more
            assert proc.poll() is None and time.monotonic() < deadline, "no workers started"
            time.sleep(0.2)
            kids = _children(proc.pid)
            workers = [k for k in kids if "resource_tracker" not in Path(f"/proc/{k}/cmdline").read_text()]
        time.sleep(1.0)  # the workers are inside their 120 s cell now
        kids = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(k) for k in kids), [k for k in kids if _alive(k)]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_database_that_cannot_be_created_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "afile").write_text("x")
    db = tmp_path / "afile" / "results.sqlite"  # its folder is a file
    assert main([*CMDS[0], "--db", str(db), "--out", str(tmp_path / "board")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ca-env: error: ") and "cannot create" in err and len(err.strip().splitlines()) == 1
