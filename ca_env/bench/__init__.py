"""The benchmark: a versioned suite of tasks, one evaluation protocol, a results database, a leaderboard.

``ca-env bench run`` evaluates policies on suite ``v0`` (random round-robin, fixed seeds and rounds)
into an SQLite file and writes ``leaderboard/``; ``ca-env bench show`` prints the ranking.
Pieces: :mod:`.suite` (tasks), :mod:`.evaluate` (protocol), :mod:`.scoring` (metrics and the
ranking formula), :mod:`.store` (SQLite), :mod:`.runner` (parallel, resumable runs),
:mod:`.report` (Markdown, HTML, plots, GIFs).
"""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ca-env bench`` (imports stay lazy so ``ca-env --help`` is fast)."""
    from ca_env.bench.cli import add_bench_parser

    add_bench_parser(sub)
