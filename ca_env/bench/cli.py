"""``ca-env bench run|show|report``."""

from __future__ import annotations

import argparse
import json
import os
import shlex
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
    from ca_env.bench.report import build_board, format_table, trusted_policies, write_report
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
    try:
        start = time.perf_counter()
        try:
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
    if not args.no_report:
        # re-run for GIFs only the policies this command named, or whose files still hash to
        # their rows' digests (a database from elsewhere names paths of its choosing)
        trusted = set(policies) | trusted_policies(store_rows)
        files = write_report(
            board,
            args.out,
            _command_line(args),
            gifs=not args.no_gifs,
            workers=workers,
            trusted=trusted,
            **_report_inputs(),
        )
        print(f"wrote {len(files)} files under {args.out}/", file=sys.stderr)
    print(format_table(board))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from ca_env.bench.report import build_board, format_table
    from ca_env.bench.store import DatabaseError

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
        print(json.dumps(board.as_json(), sort_keys=True))
    else:
        print(format_table(board))
    return 0


def _warn_stale(rows: list[dict]) -> None:
    """Say on stderr which policies changed since their rows were evaluated."""
    from ca_env.bench.protocol import policy_digest

    current: dict[str, str | None] = {}
    stale: dict[str, int] = {}
    for r in rows:
        p = r["policy"]
        if p not in current:
            try:
                current[p] = policy_digest(p)
            except Exception:  # noqa: BLE001 - a policy file that is gone cannot be checked
                current[p] = None
        if current[p] is not None and current[p] != r["policy_digest"]:
            stale[p] = stale.get(p, 0) + 1
    for p, n in stale.items():
        print(
            f"ca-env: warning: {n} rows of {p!r} come from another version of it; "
            "`ca-env bench run` re-evaluates them",
            file=sys.stderr,
        )


def cmd_report(args: argparse.Namespace) -> int:
    from ca_env.bench.report import build_board, trusted_policies, write_report

    suite = _suite(args.suite)
    with _open(_read_db(args.db), readonly=True) as store:
        rows = store.rows(suite.version)
        board = build_board(suite, rows)
    files = write_report(
        board,
        Path(args.out),
        f"make leaderboard` (the policies and budgets of the Makefile's FAST and SLOW lists: `ca-env bench run "
        f"--suite {suite.version} --policy ...",
        gifs=not args.no_gifs,
        workers=args.workers or os.cpu_count() or 1,
        trusted=trusted_policies(rows),
        **_report_inputs(),
    )
    print(f"wrote {len(files)} files under {args.out}/", file=sys.stderr)
    if args.docs:
        from ca_env.bench.report import update_docs

        changed = update_docs(board.as_json(), args.docs)
        print(f"updated {len(changed)} of {len(args.docs)} documents", file=sys.stderr)
    return 0
