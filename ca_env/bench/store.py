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
Likewise ``claims`` as in ``_CLAIMS_SCHEMA``: the cells a run is evaluating now (owner and lease),
so that concurrent runs on one file share the cells instead of each evaluating all of them.

Opening checks the file before anything writes to it: tables, columns, declared types, and the
type of every stored value (a hand-edited row with text in a numeric column is refused, with the
row named, rather than crashing the report later). A new file is built under a temporary name and
linked into place, so concurrent first runs never see a half-made database.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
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
    airborne_rounds INTEGER,          -- v2 columns (NULL in rows written before them)
    first_airborne_round INTEGER,
    livelock_round INTEGER,
    final_min_y INTEGER,
    final_width INTEGER,
    final_height INTEGER,
    compactness REAL,
    westmost_displacement REAL,
    mean_height REAL,
    shape_round INTEGER,
    PRIMARY KEY (policy, suite, task, seed)
);
"""

#: results columns added within schema version 1 (nullable): a file written before them gains them
#: on its first read-write open; a read-only open reads them as NULL
ADDED_COLUMNS = {
    "airborne_rounds": "INTEGER",
    "first_airborne_round": "INTEGER",
    "livelock_round": "INTEGER",
    "final_min_y": "INTEGER",
    "final_width": "INTEGER",
    "final_height": "INTEGER",
    "compactness": "REAL",
    "westmost_displacement": "REAL",
    "mean_height": "REAL",
    "shape_round": "INTEGER",
}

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

_CLAIMS_SCHEMA = """
CREATE TABLE IF NOT EXISTS claims (
    policy TEXT NOT NULL,
    suite TEXT NOT NULL,
    task TEXT NOT NULL,
    seed INTEGER NOT NULL,
    owner TEXT NOT NULL,              -- host:pid:token of the run evaluating the cell
    expires REAL NOT NULL,            -- unix time the lease ends unless the owner renews it
    PRIMARY KEY (policy, suite, task, seed)
);
"""

#: seconds (busy timeout) a connection waits for another process's write lock
LOCK_TIMEOUT_S = 60.0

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
    *ADDED_COLUMNS,
)


class DatabaseError(Exception):
    """The results file cannot be used (corrupt, foreign, other schema version, mixed suites)."""


def _expected_tables() -> dict[str, list[tuple[str, str, int]]]:
    """(name, declared type, not null) of every column of every table, from the schema text."""
    con = sqlite3.connect(":memory:")
    try:
        con.executescript(_SCHEMA + _FAILURES_SCHEMA + _CLAIMS_SCHEMA)
        return {
            name: [(c[1], c[2].upper(), c[3]) for c in con.execute(f"PRAGMA table_info({name})")]
            for (name,) in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
        }
    finally:
        con.close()


_EXPECTED = _expected_tables()
#: tables a version-1 file must have; the others are added on the first read-write open
_REQUIRED_TABLES = ("meta", "results")
#: the storage classes (``typeof``) a value of each declared type may have
_STORAGE = {"INTEGER": ("integer",), "REAL": ("real", "integer"), "TEXT": ("text",)}


def _check_schema(path: Path, con: sqlite3.Connection) -> None:
    """Refuse missing tables or columns, changed column types, and values of the wrong type."""
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    for name in _REQUIRED_TABLES:
        if name not in tables:
            raise DatabaseError(f"{path}: results database has no table {name!r}; left untouched")
    for name, expected in _EXPECTED.items():
        if name not in tables:
            continue
        found = {c[1]: (c[2].upper(), c[3]) for c in con.execute(f"PRAGMA table_info({name})")}
        if name == "results":  # columns added within version 1 may be missing from older files
            expected = [c for c in expected if c[0] in found or c[0] not in ADDED_COLUMNS]
        for column, decl, _notnull in expected:
            if column not in found:
                raise DatabaseError(f"{path}: table {name!r} has no column {column!r}; left untouched")
            if found[column][0] != decl:
                raise DatabaseError(
                    f"{path}: column {name}.{column} is declared {found[column][0] or 'untyped'}, "
                    f"expected {decl}; left untouched"
                )
        checks = []
        for column, decl, notnull in expected:
            allowed = _STORAGE[decl] + (() if notnull else ("null",))
            checks.append((column, decl, allowed))
        where = " OR ".join(
            f"typeof({c}) NOT IN ({', '.join(repr(a) for a in allowed)})" for c, _, allowed in checks
        )
        bad = con.execute(f"SELECT * FROM {name} WHERE {where} LIMIT 1").fetchone()
        if bad is not None:
            names = [c[1] for c in con.execute(f"PRAGMA table_info({name})")]
            values = dict(zip(names, bad, strict=True))
            for column, decl, allowed in checks:
                value = values[column]
                kind = "null" if value is None else type(value).__name__
                ok = {"int": "integer", "float": "real", "str": "text", "bytes": "blob", "null": "null"}
                if ok.get(kind, kind) not in allowed:
                    where_row = ", ".join(
                        f"{k}={values[k]!r}" for k in ("policy", "task", "seed") if k in values
                    )
                    raise DatabaseError(
                        f"{path}: table {name!r} row ({where_row}) holds {ok.get(kind, kind)} {value!r} in "
                        f"{decl} column {column!r}; left untouched"
                    )
    if "results" in tables:
        bad = con.execute(
            "SELECT policy, task, seed, task_kwargs FROM results WHERE NOT json_valid(task_kwargs) LIMIT 1"
        ).fetchone()
        if bad is not None:
            raise DatabaseError(
                f"{path}: table 'results' row (policy={bad[0]!r}, task={bad[1]!r}, seed={bad[2]!r}) holds "
                f"task_kwargs that are not JSON ({bad[3]!r}); left untouched"
            )


def _check_existing(path: Path) -> None:
    """Refuse a file that is not our database, without writing to it (read-only open)."""
    with path.open("rb") as fh:
        head = fh.read(100)
    if not head.startswith(_SQLITE_MAGIC):
        raise DatabaseError(f"{path}: not an SQLite database (corrupt or foreign file); left untouched")
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=LOCK_TIMEOUT_S)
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
        check = con.execute("PRAGMA quick_check").fetchone()[0]
        if check != "ok":
            raise DatabaseError(f"{path}: database is corrupt ({check}); left untouched")
        has_meta = con.execute(
            "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'"
        ).fetchone()
        if has_meta is None:
            raise DatabaseError(f"{path}: results database has no table 'meta'; left untouched")
        row = con.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
        if row is None or row[0] != SCHEMA_NAME:
            raise DatabaseError(f"{path}: meta table does not name schema {SCHEMA_NAME!r}; left untouched")
        _check_schema(path, con)
    except sqlite3.OperationalError as exc:
        if "locked" in str(exc) or "busy" in str(exc):
            raise DatabaseError(
                f"{path}: locked by another process for over {LOCK_TIMEOUT_S:.0f} s ({exc}); left untouched"
            ) from None
        raise DatabaseError(f"{path}: unreadable results database ({exc}); left untouched") from None
    except sqlite3.DatabaseError as exc:
        raise DatabaseError(f"{path}: corrupt SQLite file ({exc}); left untouched") from None
    finally:
        con.close()


def _create(path: Path) -> None:
    """Make a new, empty database at ``path`` atomically: built under a temporary name in the same
    folder, then hard-linked into place. A concurrent creator that links first wins; the others
    find its complete file (never an empty or half-written one) and open that instead."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        con = sqlite3.connect(tmp)
        try:
            with con:
                con.executescript(_SCHEMA + _FAILURES_SCHEMA + _CLAIMS_SCHEMA)
                con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                con.executemany(
                    "INSERT INTO meta (key, value) VALUES (?, ?)",
                    [("schema", SCHEMA_NAME), ("schema_version", str(SCHEMA_VERSION))],
                )
        finally:
            con.close()
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass  # another process created it first: use theirs
        except OSError:  # a filesystem without hard links: rename, unless someone else was first
            if not path.exists():
                os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def claim_owner() -> str:
    """``host:pid:token``, unique to this run: the owner name of its claims."""
    return f"{socket.gethostname()}:{os.getpid()}:{os.urandom(4).hex()}"


def _owner_alive(owner: str) -> bool:
    """False when the owner ran on this host and its process is gone (a killed run's claims are
    free at once); True otherwise (another host's claims end with their lease)."""
    host, _, rest = owner.partition(":")
    pid_text = rest.partition(":")[0]
    if host != socket.gethostname() or not pid_text.isdigit():
        return True
    try:
        os.kill(int(pid_text), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class ResultStore:
    """Results of benchmark cells in one SQLite file (created on first use)."""

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = Path(path)
        if not self.path.exists():
            if readonly:
                raise DatabaseError(f"{self.path}: no results database (run `ca-env bench run` first)")
            try:
                _create(self.path)
            except (OSError, sqlite3.Error) as exc:
                raise DatabaseError(f"{self.path}: cannot create the results database ({exc})") from None
        if self.path.is_dir():
            raise DatabaseError(f"{self.path}: is a directory, not a results database")
        _check_existing(self.path)
        uri = f"{self.path.resolve().as_uri()}?mode={'ro' if readonly else 'rw'}"
        self.con = sqlite3.connect(uri, uri=True, timeout=LOCK_TIMEOUT_S)
        if not readonly:
            # files written before these tables and columns existed gain them here (after the checks)
            self.con.executescript(_FAILURES_SCHEMA + _CLAIMS_SCHEMA)
            have = {c[1] for c in self.con.execute("PRAGMA table_info(results)")}
            with self.con:
                for column, decl in ADDED_COLUMNS.items():
                    if column not in have:
                        self.con.execute(f"ALTER TABLE results ADD COLUMN {column} {decl}")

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
            for table in ("failures", "claims"):
                self.con.execute(
                    f"DELETE FROM {table} WHERE policy = ? AND suite = ? AND task = ? AND seed = ?",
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
            self.con.execute(
                "DELETE FROM claims WHERE policy = ? AND suite = ? AND task = ? AND seed = ?",
                (row["policy"], row["suite"], row["task"], row["seed"]),
            )

    def claim(
        self,
        suite: str,
        cells: Iterable[tuple[str, str, int]],
        digests: dict[str, str],
        owner: str,
        lease_s: float,
        limit: int,
        done_since: str | None = None,
    ) -> tuple[list[tuple[str, str, int]], list[tuple[str, str, int]]]:
        """Claim up to ``limit`` of ``cells`` (policy, task, seed) for ``owner``, in one transaction.

        Returns (claimed, done): ``done`` are the cells that need no evaluation any more, because a
        row with the policy's current digest is stored (written at or after ``done_since``, an ISO
        date, when given: a ``--rerun`` replaces only older rows). A cell claimed by another owner
        whose lease runs and whose process lives is neither: it is left for that owner.
        """
        claimed: list[tuple[str, str, int]] = []
        done: list[tuple[str, str, int]] = []
        now = time.time()
        self.con.execute("BEGIN IMMEDIATE")
        try:
            for policy, task, seed in cells:
                key = (policy, suite, task, seed)
                row = self.con.execute(
                    "SELECT policy_digest, date FROM results WHERE policy = ? AND suite = ? AND task = ? "
                    "AND seed = ?",
                    key,
                ).fetchone()
                if (
                    row is not None
                    and row[0] == digests[policy]
                    and (done_since is None or row[1] >= done_since)
                ):
                    done.append((policy, task, seed))
                    continue
                if len(claimed) >= limit:
                    continue
                held = self.con.execute(
                    "SELECT owner, expires FROM claims WHERE policy = ? AND suite = ? AND task = ? AND seed = ?",
                    key,
                ).fetchone()
                if held is not None and held[0] != owner and held[1] > now and _owner_alive(held[0]):
                    continue
                self.con.execute(
                    "INSERT OR REPLACE INTO claims (policy, suite, task, seed, owner, expires) "
                    "VALUES (?, ?, ?, ?, ?, ?)",
                    (*key, owner, now + lease_s),
                )
                claimed.append((policy, task, seed))
            self.con.commit()
        except BaseException:
            self.con.rollback()
            raise
        return claimed, done

    def renew(self, owner: str, lease_s: float) -> None:
        """Extend the lease of every cell ``owner`` holds."""
        with self.con:
            self.con.execute("UPDATE claims SET expires = ? WHERE owner = ?", (time.time() + lease_s, owner))

    def release(self, owner: str, cell: tuple[str, str, int] | None = None, suite: str | None = None) -> None:
        """Drop ``owner``'s claims (one cell of ``suite``, or all of them)."""
        with self.con:
            if cell is None:
                self.con.execute("DELETE FROM claims WHERE owner = ?", (owner,))
            else:
                self.con.execute(
                    "DELETE FROM claims WHERE owner = ? AND policy = ? AND suite = ? AND task = ? AND seed = ?",
                    (owner, cell[0], suite, cell[1], cell[2]),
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
        have = {c[1] for c in self.con.execute("PRAGMA table_info(results)")}
        selected = ", ".join(c if c in have else f"NULL AS {c}" for c in COLUMNS)
        query = f"SELECT {selected} FROM results"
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


def keep_leases(path: str | Path, owner: str, lease_s: float) -> Callable[[], None]:
    """Renew ``owner``'s claims every third of a lease from a thread with its own connection, so a
    long cell keeps its claim; returns the function that stops it. A run that dies stops renewing
    and its cells fall free (at once on this host, when the lease ends on another)."""
    stop = threading.Event()

    def beat() -> None:
        con = sqlite3.connect(Path(path), timeout=LOCK_TIMEOUT_S, check_same_thread=False)
        try:
            while not stop.wait(lease_s / 3):
                try:
                    with con:
                        con.execute(
                            "UPDATE claims SET expires = ? WHERE owner = ?", (time.time() + lease_s, owner)
                        )
                except sqlite3.Error:
                    pass  # busy for a whole timeout: try again at the next beat
        finally:
            con.close()

    thread = threading.Thread(target=beat, name="ca-env-lease", daemon=True)
    thread.start()

    def halt() -> None:
        stop.set()
        thread.join()

    return halt
