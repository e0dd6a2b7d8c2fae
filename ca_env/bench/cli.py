"""``ca-env bench run|show|report``."""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import sqlite3
import sys
import time
from pathlib import Path

#: the suite every subcommand uses unless told otherwise (``ca_env.bench.suite.DEFAULT_SUITE``;
#: repeated here so that ``ca-env --help`` does not load numba)
DEFAULT_SUITE = "v2"


class CliError(ValueError):
    """A bad ``ca-env bench`` command line: printed as one line, exit status 2."""


#: where ``bench run`` writes by default: an ignored folder, so a run leaves the checkout clean
DEFAULT_DB = "out/leaderboard/results.sqlite"
DEFAULT_OUT = "out/leaderboard"
#: the committed leaderboard (``make leaderboard`` refreshes it); ``show``/``report`` read it
#: when no run has written ``DEFAULT_DB`` yet
COMMITTED_DB = "leaderboard/results.sqlite"
COMMITTED_OUT = "leaderboard"


def add_bench_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmark policies on a versioned suite and write the leaderboard",
        description="Benchmark policies on a versioned task suite (results in SQLite) and rank them.",
    )
    bsub = p.add_subparsers(dest="bench_command", required=True)

    run = bsub.add_parser("run", help="evaluate the cells not stored yet, then write the leaderboard")
    run.add_argument("--suite", default=DEFAULT_SUITE, help=f"suite version (default {DEFAULT_SUITE})")
    run.add_argument(
        "--policy",
        action="append",
        metavar="NAME|PATH",
        help="five, eight, twentytwo, switch, random, stay, a .rules file or a checkpoint; "
        "repeat for several (default: every reference policy present)",
    )
    run.add_argument("--tasks", nargs="+", metavar="TASK", help="only these tasks of the suite")
    run.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        metavar="SEED",
        help="only these seeds of each task (a budget for slow policies: the board marks them incomplete)",
    )
    run.add_argument("--db", default=DEFAULT_DB, help=f"results database (default {DEFAULT_DB})")
    run.add_argument("--out", default=DEFAULT_OUT, help=f"leaderboard directory (default {DEFAULT_OUT})")
    run.add_argument("--workers", type=int, default=None, help="parallel processes (default: CPU count)")
    run.add_argument("--rerun", action="store_true", help="re-evaluate cells already stored")
    run.add_argument(
        "--backend",
        choices=("process", "ray"),
        default="process",
        help="process: a local process pool (default); ray: one Ray task per cell, or per task for a policy that batches seeds (needs the ray extra)",
    )
    run.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="with --backend ray: join this Ray cluster (e.g. auto, head:6379; a token-auth cluster needs "
        "RAY_AUTH_MODE=token for an explicit address); default starts a local Ray",
    )
    run.add_argument(
        "--max-retries",
        type=int,
        default=1,
        help="with --backend ray: retries of a cell that raised or lost its worker before it is recorded as failed",
    )
    run.add_argument("--no-report", action="store_true", help="store results only; write no leaderboard")
    run.add_argument("--no-gifs", action="store_true", help="skip the per-task GIFs")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(handler=cmd_run)

    show = bsub.add_parser("show", help="print the ranked table from the database")
    show.add_argument("--suite", default=DEFAULT_SUITE, help=f"suite version (default {DEFAULT_SUITE})")
    show.add_argument(
        "--db",
        default=None,
        help=f"results database (default {DEFAULT_DB}, else the committed {COMMITTED_DB})",
    )
    show.add_argument("--json", action="store_true", help="print the board as one JSON object")
    show.set_defaults(handler=cmd_show)

    report = bsub.add_parser("report", help="rewrite the leaderboard files from the database")
    report.add_argument("--suite", default=DEFAULT_SUITE, help=f"suite version (default {DEFAULT_SUITE})")
    report.add_argument(
        "--db",
        default=None,
        help=f"results database (default {DEFAULT_DB}, else the committed {COMMITTED_DB})",
    )
    report.add_argument("--out", default=DEFAULT_OUT, help=f"leaderboard directory (default {DEFAULT_OUT})")
    report.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="NAME|PATH",
        help="a policy the GIFs may re-run (repeat for several): a database names paths of its choosing, "
        "so only the built-in policies and those named here are loaded; a GIF needing another is "
        "reused from the cache or left out",
    )
    report.add_argument("--no-gifs", action="store_true")
    report.add_argument(
        "--workers", type=int, default=None, help="processes for the GIFs (default: CPU count)"
    )
    report.add_argument(
        "--docs",
        nargs="+",
        type=Path,
        metavar="MD",
        default=[],
        help="also rewrite the generated leaderboard blocks of these Markdown files (README.md ...)",
    )
    report.set_defaults(handler=cmd_report)

    claims = bsub.add_parser(
        "claims",
        help="list the cells runs have claimed in the database; --clear frees stale ones",
        description="List the claims (cells a run is evaluating) of a results database, with why each "
        "holds or not; --clear deletes every claim not held by a live run on this host.",
    )
    claims.add_argument("--db", default=DEFAULT_DB, help=f"results database (default {DEFAULT_DB})")
    claims.add_argument(
        "--clear",
        action="store_true",
        help="delete the claims of dead, expired or impossible leases and of other hosts (whose runs "
        "this host cannot see: clear them only when those runs are gone)",
    )
    claims.set_defaults(handler=cmd_claims)

    from ca_env.bench.submit import add_parsers  # bench submit, bench merge

    add_parsers(bsub, DEFAULT_SUITE, DEFAULT_DB)


def _suite(version: str):
    from ca_env.bench.suite import get_suite

    try:
        return get_suite(version)
    except KeyError as exc:
        raise CliError(exc.args[0]) from None


def _open(db: str, readonly: bool):
    from ca_env.bench.store import DatabaseError, ResultStore

    try:
        return ResultStore(db, readonly=readonly)
    except DatabaseError as exc:
        raise CliError(str(exc)) from None


def _read_db(db: str | None) -> str:
    """``--db`` as given, else the last run's database, else the committed leaderboard's."""
    if db is not None:
        return db
    if Path(DEFAULT_DB).exists():
        return DEFAULT_DB
    from ca_env.bench.submit import committed_board  # the checkout's, else the installed copy

    return str(committed_board() or COMMITTED_DB)


def _report_inputs() -> dict[str, Path]:
    """What a report reads besides the rows: the committed GIFs (reused when their policies, task
    and seed are unchanged) and the learning-curve CSVs beside the shipped checkpoints."""
    from ca_env.bench.identity import REPO_ROOT

    if REPO_ROOT is None:  # an installed package: no committed GIFs or curves to reuse
        return {}
    return {"gif_cache": REPO_ROOT / COMMITTED_OUT, "curves_dir": REPO_ROOT / "baselines" / "learned"}


def _command_line(args: argparse.Namespace) -> str:
    parts = ["ca-env", "bench", "run", "--suite", args.suite]
    for p in args.policy or []:
        parts += ["--policy", p]
    if args.tasks:
        parts += ["--tasks", *args.tasks]
    if args.seeds:
        parts += ["--seeds", *map(str, args.seeds)]
    return shlex.join(parts)


def cmd_run(args: argparse.Namespace) -> int:
    from ca_env.bench.protocol import available_reference_policies
    from ca_env.bench.ray_backend import RayUnavailableError
    from ca_env.bench.report import build_board, format_table, write_report
    from ca_env.bench.runner import run_suite
    from ca_env.bench.store import DatabaseError

    suite = _suite(args.suite)
    policies = list(dict.fromkeys(args.policy or available_reference_policies()))
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise CliError(f"--workers must be >= 1, got {workers}")
    if args.address and args.backend != "ray":
        raise CliError("--address needs --backend ray")
    if args.max_retries < 0:
        raise CliError(f"--max-retries must be >= 0, got {args.max_retries}")
    store = _open(args.db, readonly=False)
    previous = _end_on_sigterm()
    try:
        start = time.perf_counter()
        try:
            warn_foreign_claims(store, suite.version)
            counts = run_suite(
                suite,
                store,
                policies,
                args.tasks,
                workers=workers,
                rerun=args.rerun,
                progress=not args.no_progress,
                backend=args.backend,
                address=args.address,
                max_retries=args.max_retries,
                seeds=args.seeds,
            )
        except DatabaseError as exc:
            raise CliError(str(exc)) from None
        except KeyError as exc:
            raise CliError(exc.args[0]) from None
        except RayUnavailableError as exc:
            raise CliError(str(exc)) from None
        except sqlite3.Error as exc:  # read-only file or folder, full disk: the rows stored stay
            raise CliError(
                f"{args.db}: cannot write the results ({exc}); the rows already stored are kept"
            ) from None
        elapsed = time.perf_counter() - start
        where = f"{workers} workers" if args.backend == "process" else f"ray {args.address or 'local'}"
        shared = f", {counts['by_other']} by a concurrent run" if counts.get("by_other") else ""
        print(
            f"suite {suite.version}: {counts['evaluated']} cells evaluated, {counts['skipped']} already stored"
            f"{shared} ({elapsed:.1f} s, {where}) -> {args.db}",
            file=sys.stderr,
        )
        if counts.get("failed"):
            print(
                f"ca-env: warning: {counts['failed']} cells failed after {args.max_retries} retries; their errors "
                f"are in the failures table of {args.db}, and the next run tries them again",
                file=sys.stderr,
            )
        store_rows = store.rows(suite.version)
        board = build_board(suite, store_rows)
    finally:
        store.close()
        signal.signal(signal.SIGTERM, previous)
    if not args.no_report:
        # re-run for GIFs only the policies this command named and the package's own (a database
        # from elsewhere names paths of its choosing, and a stored digest is not trust)
        from ca_env.bench.identity import canonical_spec

        trusted = builtin_policies() | set(policies) | {canonical_spec(p) for p in policies}
        try:
            files = write_report(
                board,
                args.out,
                _command_line(args),
                gifs=not args.no_gifs,
                workers=workers,
                trusted=trusted,
                **_report_inputs(),
            )
        except OSError as exc:
            raise CliError(
                f"{args.out}: cannot write the leaderboard ({exc}); the results in {args.db} are kept"
            ) from None
        print(f"wrote {len(files)} files under {args.out}/", file=sys.stderr)
    print(format_table(board))
    return 0


def _end_on_sigterm():
    """SIGTERM ends ``bench run`` as Ctrl-C does (its pool workers killed, its claims released),
    not by the default abrupt exit; returns the handler it replaced."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        return signal.signal(signal.SIGTERM, interrupt)
    except ValueError:  # not the main thread (an embedding program): leave its handler alone
        return signal.getsignal(signal.SIGTERM)


def cmd_show(args: argparse.Namespace) -> int:
    from ca_env.bench.report import build_board, format_table
    from ca_env.bench.store import DatabaseError
    from ca_env.core import strict_json

    suite = _suite(args.suite)
    with _open(_read_db(args.db), readonly=True) as store:
        try:
            store.check_suite(suite.version, suite.hash)
        except DatabaseError as exc:
            raise CliError(str(exc)) from None
        rows = store.rows(suite.version)
        board = build_board(suite, rows)
    _warn_stale(rows)
    if args.json:
        print(strict_json.dumps(board.as_json(), sort_keys=True))
    else:
        print(format_table(board))
    return 0


#: the largest policy file ``bench show`` hashes to tell a stale row (a checkpoint is < 1 MB)
_MAX_HASHED_BYTES = 256 * 1024**2


def builtin_policies() -> set[str]:
    """The policy names defined by the package itself (five, eight, ...), unless a path of that
    name in the current directory would shadow them: running these loads no file a database names."""
    from ca_env.bench.identity import NAMED_POLICIES

    return {name for name in NAMED_POLICIES if not os.path.lexists(name)}


def _digest_without_loading(spec: str) -> str | None:
    """The stored-digest of ``spec`` when it can be had by hashing bytes alone (a regular file of
    sane size, a built-in name); None otherwise: a directory (an RLlib checkpoint) would have to
    be loaded, and a database is data, so ``bench show`` never loads a policy it names."""
    import stat as _stat

    from ca_env.bench.protocol import policy_digest

    if spec in builtin_policies():
        return policy_digest(spec)
    try:
        info = os.stat(spec)
    except (OSError, ValueError):
        return None
    if not _stat.S_ISREG(info.st_mode) or info.st_size > _MAX_HASHED_BYTES:
        return None
    try:
        return policy_digest(spec)
    except (OSError, ValueError):
        return None


def _warn_stale(rows: list[dict]) -> None:
    """Say on stderr which policies changed since their rows were evaluated (by hashing their
    files: nothing is loaded)."""
    current: dict[str, str | None] = {}
    stale: dict[str, int] = {}
    for r in rows:
        p = r["policy"]
        if p not in current:
            current[p] = _digest_without_loading(p)
        if current[p] is not None and current[p] != r["policy_digest"]:
            stale[p] = stale.get(p, 0) + 1
    for p, n in stale.items():
        print(
            f"ca-env: warning: {n} rows of {p!r} come from another version of it; "
            "`ca-env bench run` re-evaluates them",
            file=sys.stderr,
        )


def cmd_report(args: argparse.Namespace) -> int:
    from ca_env.bench.identity import canonical_spec
    from ca_env.bench.report import build_board, write_report

    suite = _suite(args.suite)
    with _open(_read_db(args.db), readonly=True) as store:
        rows = store.rows(suite.version)
        board = build_board(suite, rows)
    # a stored digest is not trust (whoever ships the database can ship the file beside it): the
    # GIFs re-run the package's own policies and those named on this command line, no others
    trusted = builtin_policies() | {canonical_spec(p) for p in args.policy} | set(args.policy)
    files = write_report(
        board,
        Path(args.out),
        f"make leaderboard` (the policies and budgets of the Makefile's FAST and SLOW lists: `ca-env bench run "
        f"--suite {suite.version} --policy ...",
        gifs=not args.no_gifs,
        workers=args.workers or os.cpu_count() or 1,
        trusted=trusted,
        **_report_inputs(),
    )
    print(f"wrote {len(files)} files under {args.out}/", file=sys.stderr)
    if args.docs:
        from ca_env.bench.report import update_docs

        changed = update_docs(board.as_json(), args.docs)
        print(f"updated {len(changed)} of {len(args.docs)} documents", file=sys.stderr)
    return 0


def cmd_claims(args: argparse.Namespace) -> int:
    """List the claims of ``--db`` (owner, cells, lease, status); ``--clear`` frees the stale
    ones and those of other hosts, whose runs this host cannot see."""
    from ca_env.bench.store import DatabaseError

    store = _open(args.db, readonly=not args.clear)
    try:
        claims = store.claims()
        by_owner: dict[tuple[str, str], list[dict]] = {}
        for c in claims:
            by_owner.setdefault((c["owner"], c["status"]), []).append(c)
        now = time.time()
        for (owner, status), held in sorted(by_owner.items()):
            ends = held[0]["expires"]
            lease = (
                f"lease ends in {ends - now:.0f} s"
                if status not in ("impossible expiry",)
                else f"expires={ends!r}"
            )
            print(f"{owner}: {len(held)} cells, {status} ({lease})")
        if not claims:
            print(f"{args.db}: no claims")
        if args.clear:
            try:
                n = store.clear_claims(("impossible expiry", "expired", "dead", "other host"))
            except sqlite3.Error as exc:
                raise CliError(f"{args.db}: cannot clear the claims ({exc})") from None
            print(
                f"cleared {n} claims ({len(claims) - n} held by live runs on this host kept)", file=sys.stderr
            )
    except DatabaseError as exc:
        raise CliError(str(exc)) from None
    finally:
        store.close()
    return 0


def warn_foreign_claims(store, suite: str) -> None:
    """Before a run: say which claims it will not wait for (impossible expiry) and which it will
    (other hosts' leases), so a run never waits in silence."""
    claims = [c for c in store.claims() if c["suite"] == suite]
    impossible = [c for c in claims if c["status"] == "impossible expiry"]
    foreign = [c for c in claims if c["status"] == "other host"]
    if impossible:
        print(
            f"ca-env: warning: {len(impossible)} claims in {store.path} have an impossible expiry (not "
            "written by a run); they are ignored: `ca-env bench claims --clear` removes them",
            file=sys.stderr,
        )
    if foreign:
        owners = sorted({c["owner"] for c in foreign})
        last = max(c["expires"] for c in foreign) - time.time()
        print(
            f"ca-env: warning: {len(foreign)} cells are claimed by a run on another host ({', '.join(owners)}); "
            f"this run waits for them up to {last:.0f} s, until their lease ends: if that run is gone, "
            "`ca-env bench claims --clear` frees them",
            file=sys.stderr,
        )
