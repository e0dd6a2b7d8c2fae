"""The results database: one SQLite file, one row per policy x task x seed.

Rows are added over time and re-ranked on demand; each row is committed in its own transaction
as soon as its cell finishes, so an interrupted run loses nothing already written and the next
run skips the stored cells. A file that is not a results database of this schema (corrupt, some
other SQLite file, another schema version) is refused before anything writes to it.

Schema version 1: ``PRAGMA application_id`` = ``APPLICATION_ID``, ``PRAGMA user_version`` = 1,
``meta(key, value)`` holding ``schema = ca_env.bench.results``, and ``results`` as in ``_SCHEMA``.
Also within version 1 (added without a bump: older files gain it on their first read-write open,
older code ignores it): ``failures`` as in ``_FAILURES_SCHEMA``, one row per cell that still
failed after its retries (``--backend ray``), with its error; a later successful row of the cell
deletes it, and a run plans a failed cell again like any cell without a result.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable
from pathlib import Path
from typing import Any

SCHEMA_NAME = "ca_env.bench.results"
SCHEMA_VERSION = 1
APPLICATION_ID = 0x43414256  # "CABV"
_SQLITE_MAGIC = b"SQLite format 3\x00"

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE results (
    policy TEXT NOT NULL,             -- leaderboard name / spec
    policy_digest TEXT NOT NULL,      -- hash of the rule text or checkpoint
    suite TEXT NOT NULL,              -- suite version, e.g. v0
    suite_hash TEXT NOT NULL,         -- hash of every task definition of that version
    task TEXT NOT NULL,
    env_id TEXT NOT NULL,
    task_kwargs TEXT NOT NULL,        -- JSON: shape, terrain, rounds
    seed INTEGER NOT NULL,
    rounds INTEGER NOT NULL,
    modules INTEGER NOT NULL,
    velocity REAL NOT NULL,
    displacement REAL NOT NULL,
    passed INTEGER NOT NULL,
    pass_round INTEGER,
    connected_share REAL NOT NULL,
    splits INTEGER NOT NULL,
    first_split_round INTEGER,
    components_final INTEGER NOT NULL,
    largest_final REAL NOT NULL,
    deadlock_round INTEGER,
    moves INTEGER NOT NULL,
    evaluator TEXT NOT NULL,          -- simulator | policy-runner
    scheduler TEXT NOT NULL,
    git_commit TEXT NOT NULL,
    hardware TEXT NOT NULL,
    date TEXT NOT NULL,               -- UTC ISO 8601
    wall_s REAL NOT NULL,
    PRIMARY KEY (policy, suite, task, seed)
);
"""

_FAILURES_SCHEMA = """
CREATE TABLE IF NOT EXISTS failures (
    policy TEXT NOT NULL,
    policy_digest TEXT NOT NULL,
    suite TEXT NOT NULL,
    suite_hash TEXT NOT NULL,
    task TEXT NOT NULL,
    seed INTEGER NOT NULL,
    attempts INTEGER NOT NULL,        -- tries made (first attempt plus retries)
    error TEXT NOT NULL,              -- the last attempt's error (type and message / trace)
    backend TEXT NOT NULL,            -- e.g. ray
    git_commit TEXT NOT NULL,
    hardware TEXT NOT NULL,
    date TEXT NOT NULL,               -- UTC ISO 8601
    PRIMARY KEY (policy, suite, task, seed)
);
"""

#: failure columns in table order
FAILURE_COLUMNS = (
    "policy",
    "policy_digest",
    "suite",
    "suite_hash",
    "task",
    "seed",
    "attempts",
    "error",
    "backend",
    "git_commit",
    "hardware",
    "date",
)

#: result columns in table order
COLUMNS = (
    "policy",
    "policy_digest",
    "suite",
    "suite_hash",
    "task",
    "env_id",
    "task_kwargs",
    "seed",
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
    "scheduler",
    "git_commit",
    "hardware",
    "date",
    "wall_s",
)


class DatabaseError(Exception):
    """The results file cannot be used (corrupt, foreign, other schema version, mixed suites)."""


def _check_existing(path: Path) -> None:
    """Refuse a file that is not our database, without writing to it (read-only open)."""
    with path.open("rb") as fh:
        head = fh.read(100)
    if not head.startswith(_SQLITE_MAGIC):
        raise DatabaseError(f"{path}: not an SQLite database (corrupt or foreign file); left untouched")
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise DatabaseError(f"{path}: cannot open ({exc}); left untouched") from None
    try:
        app_id = con.execute("PRAGMA application_id").fetchone()[0]
        version = con.execute("PRAGMA user_version").fetchone()[0]
        if app_id != APPLICATION_ID:
            raise DatabaseError(
                f"{path}: an SQLite file of another application, not a ca_env results database; left untouched"
            )
        if version != SCHEMA_VERSION:
            raise DatabaseError(
                f"{path}: results schema version {version}, this code reads version {SCHEMA_VERSION}; left untouched"
            )
        row = con.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
        if row is None or row[0] != SCHEMA_NAME:
            raise DatabaseError(f"{path}: meta table does not name schema {SCHEMA_NAME!r}; left untouched")
        check = con.execute("PRAGMA quick_check").fetchone()[0]
        if check != "ok":
            raise DatabaseError(f"{path}: database is corrupt ({check}); left untouched")
    except sqlite3.DatabaseError as exc:
        raise DatabaseError(f"{path}: corrupt SQLite file ({exc}); left untouched") from None
    finally:
        con.close()


class ResultStore:
    """Results of benchmark cells in one SQLite file (created on first use)."""

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = Path(path)
        if self.path.exists():
            if self.path.is_dir():
                raise DatabaseError(f"{self.path}: is a directory, not a results database")
            _check_existing(self.path)
            uri = f"{self.path.resolve().as_uri()}?mode={'ro' if readonly else 'rw'}"
            self.con = sqlite3.connect(uri, uri=True)
            if not readonly:
                self.con.executescript(_FAILURES_SCHEMA)  # files written before the table existed
        elif readonly:
            raise DatabaseError(f"{self.path}: no results database (run `ca-env bench run` first)")
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.con = sqlite3.connect(self.path)
            with self.con:
                self.con.executescript(_SCHEMA + _FAILURES_SCHEMA)
                self.con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                self.con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                self.con.executemany(
                    "INSERT INTO meta (key, value) VALUES (?, ?)",
                    [("schema", SCHEMA_NAME), ("schema_version", str(SCHEMA_VERSION))],
                )

    def close(self) -> None:
        self.con.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def check_suite(self, suite: str, suite_hash: str) -> None:
        """Refuse to mix results of one suite version whose task definitions differ."""
        rows = self.con.execute(
            "SELECT DISTINCT suite_hash FROM results WHERE suite = ? AND suite_hash != ?", (suite, suite_hash)
        ).fetchall()
        if rows:
            other = ", ".join(r[0] for r in rows)
            raise DatabaseError(
                f"{self.path}: holds suite {suite} results with task hash {other}, but suite {suite} "
                f"here hashes to {suite_hash}: a task changed without a new suite version"
            )

    def stored_cells(self, suite: str) -> dict[tuple[str, str, int], str]:
        """(policy, task, seed) -> policy digest, for every row of the suite."""
        cur = self.con.execute(
            "SELECT policy, task, seed, policy_digest FROM results WHERE suite = ?", (suite,)
        )
        return {(p, t, int(s)): d for p, t, s, d in cur}

    def write(self, row: dict[str, Any]) -> None:
        """Insert (or replace a stale) row in its own transaction."""
        missing = [c for c in COLUMNS if c not in row]
        if missing:
            raise ValueError(f"result row lacks columns {missing}")
        values = [row[c] for c in COLUMNS]
        with self.con:
            self.con.execute(
                f"INSERT OR REPLACE INTO results ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})",
                values,
            )
            self.con.execute(
                "DELETE FROM failures WHERE policy = ? AND suite = ? AND task = ? AND seed = ?",
                (row["policy"], row["suite"], row["task"], row["seed"]),
            )

    def write_failure(self, row: dict[str, Any]) -> None:
        """Record (or replace) a cell that failed after its retries, in its own transaction."""
        missing = [c for c in FAILURE_COLUMNS if c not in row]
        if missing:
            raise ValueError(f"failure row lacks columns {missing}")
        with self.con:
            self.con.execute(
                f"INSERT OR REPLACE INTO failures ({', '.join(FAILURE_COLUMNS)}) "
                f"VALUES ({', '.join('?' * len(FAILURE_COLUMNS))})",
                [row[c] for c in FAILURE_COLUMNS],
            )

    def failures(self, suite: str | None = None) -> list[dict[str, Any]]:
        """The failed cells (none for a file older than the table, opened read-only)."""
        has_table = self.con.execute(
            "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'failures'"
        ).fetchone()
        if has_table is None:
            return []
        query = f"SELECT {', '.join(FAILURE_COLUMNS)} FROM failures"
        args: tuple = ()
        if suite is not None:
            query += " WHERE suite = ?"
            args = (suite,)
        query += " ORDER BY policy, task, seed"
        return [dict(zip(FAILURE_COLUMNS, values, strict=True)) for values in self.con.execute(query, args)]

    def write_many(self, rows: Iterable[dict[str, Any]]) -> None:
        for row in rows:
            self.write(row)

    def rows(self, suite: str | None = None) -> list[dict[str, Any]]:
        query = f"SELECT {', '.join(COLUMNS)} FROM results"
        args: tuple = ()
        if suite is not None:
            query += " WHERE suite = ?"
            args = (suite,)
        query += " ORDER BY policy, task, seed"
        out = []
        for values in self.con.execute(query, args):
            row = dict(zip(COLUMNS, values, strict=True))
            row["task_kwargs"] = json.loads(row["task_kwargs"])
            out.append(row)
        return out

    def suites(self) -> list[str]:
        return [r[0] for r in self.con.execute("SELECT DISTINCT suite FROM results ORDER BY suite")]
