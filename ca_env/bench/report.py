"""Rank stored results and write the leaderboard: LEADERBOARD.md, index.html, plots, GIFs.

Scores are recomputed from the stored metrics with :mod:`ca_env.bench.scoring` every time, so
a change of formula re-ranks old runs without re-evaluating them.
"""

from __future__ import annotations

import html
import json
import math
import re
from collections import defaultdict
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ca_env.bench import scoring
from ca_env.bench.identity import PolicyIdentity, identity_or_fallback
from ca_env.bench.lineage import lineage_of
from ca_env.bench.suite import FAMILIES, SPLITS, Suite, Task
from ca_env.core import strict_json

PLOT_IQM = "iqm.png"
PLOT_VELOCITY = "velocity_vs_size.png"
PLOT_PASS = "pass_rate.png"
PLOT_SEEDS = "per_seed.png"
PLOT_PROFILES = "profiles.png"
PLOT_CURVES = "learning_curves.png"
PLOTS = (PLOT_IQM, PLOT_PROFILES, PLOT_VELOCITY, PLOT_PASS, PLOT_SEEDS, PLOT_CURVES)
GIF_DIR = "gifs"
#: bump when the GIFs' drawing changes, so cached GIFs are drawn again
GIF_STYLE = 2
#: per-cell metrics two runners of one policy must agree on (the store's metric columns)
AGREEMENT_COLUMNS = (
    "velocity",
    "displacement",
    "passed",
    "pass_round",
    "connected_share",
    "splits",
    "first_split_round",
    "components_final",
    "largest_final",
    "moves",
)
_RUNNER_PREFERENCE = {"rules": 0, "python": 1, "checkpoint": 2, "missing": 3}


_CONTROL = re.compile(r"[\x00-\x1f\x7f\u0085\u2028\u2029]")


def shown_name(text: str) -> str:
    """A name as every generated file shows it: control characters (a newline in a file name)
    written as escapes, so a name can never start a new row, line or element."""
    return _CONTROL.sub(lambda m: m[0].encode("unicode_escape").decode("ascii"), str(text))


def _md(text: str) -> str:
    """A name in a Markdown table cell: :func:`shown_name`, and ``|`` escaped (not a new cell)."""
    return shown_name(text).replace("|", "\\|")


def cell_success(task: Task, row: dict[str, Any]) -> bool:
    """The pass-rate heatmap's success: whole (never split) and, on an obstacle task, past it;
    on flat ground, at least half the caterpillar's speed."""
    if row["splits"] > 0:
        return False
    if task.pass_x is not None:
        return row["pass_round"] is not None
    return row["velocity"] >= 0.5 * task.v_ref


@dataclass
class TaskResult:
    """One policy on one task: the score per seed, its mean and the mean's 95 % interval."""

    seeds: int
    score: float  # mean over seeds (= mean)
    mean: float
    ci95: tuple[float, float]  # stratified (here: plain) bootstrap percentile interval of the mean
    per_seed: list[dict[str, Any]]  # seed order: seed, score, velocity, passed, splits
    velocity: float
    success_share: float
    passed_share: float | None  # None on tasks without obstacle
    pass_round: float | None  # mean over passing seeds
    connected_share: float
    splits: float
    largest_final: float
    deadlocks: int  # seeds that deadlocked
    livelocks: int = 0  # seeds that livelocked
    airborne: int = 0  # seeds with a round that ended airborne
    failed: int = 0  # v2: seeds that failed (split or airborne)
    compactness: float | None = None  # mean final bounding-box volume / modules
    final_extent: tuple[float, float] | None = None  # mean final (width, height)


@dataclass
class PolicyResult:
    policy: str  # the short name shown (name, or name@hash when two contents share a name)
    key: str = ""  # name@content: the identity
    runners: dict[str, str] = field(default_factory=dict)  # runner -> spec
    tasks: dict[str, TaskResult] = field(default_factory=dict)
    score: float = float("nan")  # the ranking score: 100 x iqm
    ci95: tuple[float, float] = (float("nan"), float("nan"))  # of score
    iqm: float = float("nan")  # interquartile mean of normalised run scores
    mean: float = float("nan")  # mean over tasks of the task means (v0's score)
    runs: int = 0
    complete: bool = False
    evaluators: tuple[str, ...] = ()
    runners_agree: bool | None = None  # None: only one runner ran a cell
    runners_compared: int = 0  # cells both runners ran
    runners_disagree: list[str] = field(default_factory=list)  # "task/seed" where they differ
    p_improve_next: tuple[float, float, float] | None = None  # P(this > next ranked), ci
    cell_wall_s: float = float("nan")  # median wall time of a cell (as stored; machine-dependent)
    # v2 (suites with splits): the headline is over the test split
    statistic: str = "iqm"  # what score is 100 x: "iqm" (v0, v1) or "mean" (v2)
    splits: dict[str, dict[str, Any]] = field(default_factory=dict)  # split -> score, ci95, iqm, runs
    families: dict[str, dict[str, Any]] = field(default_factory=dict)  # family -> score, ci95, runs
    failure_rate: float = float("nan")  # share of test runs that failed
    split_runs: int = 0  # test runs with a split
    airborne_runs: int = 0  # test runs with a round that ended airborne
    deadlock_runs: int = 0
    livelock_runs: int = 0
    lineage: dict[str, Any] = field(default_factory=dict)


@dataclass
class Board:
    suite: Suite
    policies: list[PolicyResult]  # ranked
    rows: int
    commits: list[str]
    hardware: list[str]
    dates: tuple[str, str] | None

    def as_json(self) -> dict[str, Any]:
        v2 = self.suite.has_splits
        if v2:
            statistics = {
                "score": f"{scoring.NORMALISER:g} x mean of normalised run scores over the test split "
                "(every run counts: a failed run scores "
                f"{scoring.FAIL_SCORE / scoring.NORMALISER:g})",
                "iqm": "interquartile mean of the same runs (secondary)",
                "ci95": f"95% stratified bootstrap percentile interval, {scoring.BOOTSTRAP_REPS} "
                f"resamples, seed {scoring.BOOTSTRAP_SEED}",
                "failure": "a run fails when the robot splits or a round ends with no module touching the terrain",
                "families": "score over the test split's tasks of each family",
            }
        else:
            statistics = {
                "score": f"{scoring.NORMALISER:g} x iqm",
                "iqm": "interquartile mean of normalised run scores (cell score / "
                f"{scoring.NORMALISER:g}), all runs of all tasks",
                "ci95": f"95% stratified bootstrap percentile interval, {scoring.BOOTSTRAP_REPS} "
                f"resamples, seed {scoring.BOOTSTRAP_SEED}",
            }
        out: dict[str, Any] = {
            "suite": self.suite.version,
            "suite_hash": self.suite.hash,
            "rows": self.rows,
            "commits": self.commits,
            "hardware": self.hardware,
            "dates": list(self.dates) if self.dates else None,
            "tasks": [t.name for t in self.suite.tasks],
            "statistics": statistics,
            "ranking": [],
        }
        if v2:
            out["splits"] = {split: [t.name for t in self.suite.split(split)] for split in SPLITS}
            out["families"] = {f: [t.name for t in self.suite.tasks if t.family == f] for f in FAMILIES}
        for i, p in enumerate(self.policies):
            entry: dict[str, Any] = {
                "rank": i + 1,
                "policy": p.policy,
                "key": p.key,
                "runners": p.runners,
                "score": p.score,
                "ci95": list(p.ci95),
                "iqm": p.iqm,
                "mean": p.mean,
                "runs": p.runs,
                "complete": p.complete,
                "evaluators": list(p.evaluators),
                "runners_agree": p.runners_agree,
                "runners_compared": p.runners_compared,
                "p_improve_next": list(p.p_improve_next) if p.p_improve_next else None,
                "lineage": p.lineage,
                "tasks": {
                    name: {
                        **tr.__dict__,
                        "ci95": list(tr.ci95),
                        "final_extent": list(tr.final_extent) if tr.final_extent else None,
                    }
                    for name, tr in p.tasks.items()
                },
            }
            if v2:
                entry.update(
                    failure_rate=p.failure_rate,
                    split_runs=p.split_runs,
                    airborne_runs=p.airborne_runs,
                    deadlock_runs=p.deadlock_runs,
                    livelock_runs=p.livelock_runs,
                    families=p.families,
                    splits=p.splits,
                )
            out["ranking"].append(entry)
        return out


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def _row_score(task: Task, r: dict[str, Any]) -> float:
    """A stored run's score under its suite's law (v2 for suites with splits)."""
    return scoring.run_score(r, task)


def _optional_mean(values: list[Any]) -> float | None:
    known = [v for v in values if v is not None]
    return _mean(known) if known else None


def _merge_runners(
    specs: dict[str, PolicyIdentity], rows_by_spec: dict[str, list[dict[str, Any]]]
) -> tuple[dict[tuple[str, int], dict[str, Any]], int, list[str]]:
    """One row per (task, seed) from a policy's runners (the compiled one first), and the cells
    where two runners ran the same cell: how many, and where their metrics differ."""
    order = sorted(specs, key=lambda s: (_RUNNER_PREFERENCE.get(specs[s].runner, 9), s))
    cells: dict[tuple[str, int], dict[str, Any]] = {}
    compared, differ = 0, []
    for spec in order:
        for r in rows_by_spec[spec]:
            cell = (r["task"], int(r["seed"]))
            if cell not in cells:
                cells[cell] = r
                continue
            compared += 1
            if any(cells[cell][c] != r[c] for c in AGREEMENT_COLUMNS):
                differ.append(f"{cell[0]}/{cell[1]}")
    return cells, compared, differ


def build_board(suite: Suite, rows: list[dict[str, Any]]) -> Board:
    """Aggregate the rows of one suite version (and its current hash) into a ranked board: one
    entry per policy identity, IQM with intervals, per-task means with intervals."""
    rows = [r for r in rows if r["suite"] == suite.version and r["suite_hash"] == suite.hash]
    known = {t.name for t in suite.tasks}
    rows = [r for r in rows if r["task"] in known]
    rows_by_spec: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        rows_by_spec[r["policy"]].append(r)
    identities = {s: identity_or_fallback(s, rs[0]["policy_digest"]) for s, rs in rows_by_spec.items()}
    groups: dict[str, dict[str, PolicyIdentity]] = defaultdict(dict)
    for spec, ident in identities.items():
        groups[ident.key][spec] = ident
    names = defaultdict(set)
    for key, specs in groups.items():
        names[next(iter(specs.values())).name].add(key)
    results: list[PolicyResult] = []
    for key, specs in groups.items():
        ident = next(iter(specs.values()))
        label = shown_name(ident.name if len(names[ident.name]) == 1 else key)
        cells, compared, differ = _merge_runners(specs, rows_by_spec)
        p = PolicyResult(
            policy=label,
            key=key,
            runners={specs[s].runner: s for s in sorted(specs)},
            runners_agree=(not differ) if compared else None,
            runners_compared=compared,
            runners_disagree=differ,
            evaluators=tuple(sorted({r["evaluator"] for s in specs for r in rows_by_spec[s]})),
        )
        by_task: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for (task_name, _seed), r in sorted(cells.items()):
            by_task[task_name].append(r)
        runs_per_task = []
        rows_of_task: dict[str, list[dict[str, Any]]] = {}
        for t in suite.tasks:
            cell_rows = by_task.get(t.name)
            if not cell_rows:
                continue
            scores = np.array([_row_score(t, r) for r in cell_rows])
            mean, ci = scoring.interval_estimate([scores], "mean")
            passing = [r["pass_round"] for r in cell_rows if r["pass_round"] is not None]
            obstacle = t.pass_x is not None
            p.tasks[t.name] = TaskResult(
                seeds=len(cell_rows),
                score=mean,
                mean=mean,
                ci95=ci,
                per_seed=[
                    {
                        "seed": int(r["seed"]),
                        "score": float(sc),
                        "velocity": r["velocity"],
                        "passed": bool(r["passed"]),
                        "splits": r["splits"],
                    }
                    for r, sc in zip(cell_rows, scores, strict=True)
                ],
                velocity=_mean([r["velocity"] for r in cell_rows]),
                success_share=_mean([float(cell_success(t, r)) for r in cell_rows]),
                passed_share=len(passing) / len(cell_rows) if obstacle else None,
                pass_round=_mean(passing) if passing else None,
                connected_share=_mean([r["connected_share"] for r in cell_rows]),
                splits=_mean([r["splits"] for r in cell_rows]),
                largest_final=_mean([r["largest_final"] for r in cell_rows]),
                deadlocks=sum(r["deadlock_round"] is not None for r in cell_rows),
                livelocks=sum(r.get("livelock_round") is not None for r in cell_rows),
                airborne=sum((r.get("airborne_rounds") or 0) > 0 for r in cell_rows),
                failed=sum(scoring.failed(r) for r in cell_rows),
                compactness=_optional_mean([r.get("compactness") for r in cell_rows]),
                final_extent=(
                    (
                        _mean([r["final_width"] for r in cell_rows]),
                        _mean([r["final_height"] for r in cell_rows]),
                    )
                    if all(r.get("final_width") is not None for r in cell_rows)
                    else None
                ),
            )
            runs_per_task.append(scores / scoring.NORMALISER)
            rows_of_task[t.name] = cell_rows
        if suite.has_splits:
            _aggregate_v2(p, suite, rows_of_task)
        else:
            p.iqm, (lo, hi) = scoring.interval_estimate(runs_per_task, "iqm")
            p.score = scoring.NORMALISER * p.iqm
            p.ci95 = (scoring.NORMALISER * lo, scoring.NORMALISER * hi)
        p.lineage = lineage_of(next(iter(specs)))
        p.mean = _mean([tr.mean for tr in p.tasks.values()])
        p.runs = sum(len(r) for r in runs_per_task)
        p.cell_wall_s = float(np.median([r["wall_s"] for r in cells.values()]))
        p.complete = all(t.name in p.tasks and p.tasks[t.name].seeds == len(t.seeds) for t in suite.tasks)
        results.append(p)
    ranked = sorted(results, key=lambda p: (not p.complete, -p.score, p.policy))
    complete = [p for p in ranked if p.complete]
    for a, b in zip(complete, complete[1:], strict=False):
        pt, (lo, hi) = scoring.probability_of_improvement_interval(
            _matrix(suite, a), _matrix(suite, b), reps=500
        )
        a.p_improve_next = (pt, lo, hi)
    dates = sorted(r["date"] for r in rows)
    return Board(
        suite=suite,
        policies=ranked,
        rows=len(rows),
        commits=sorted({r["git_commit"] for r in rows}),
        hardware=sorted({r["hardware"] for r in rows}),
        dates=(dates[0], dates[-1]) if dates else None,
    )


def headline_tasks(suite: Suite) -> tuple[Task, ...]:
    """The tasks the ranking score is computed on: the test split (v2), else every task."""
    return suite.split("test") if suite.has_splits else suite.tasks


def _aggregate_v2(p: PolicyResult, suite: Suite, rows_of_task: dict[str, list[dict[str, Any]]]) -> None:
    """The v2 statistics of one policy: 100 x the mean (nothing trimmed) of its normalised run
    scores over the test split with a stratified bootstrap interval, the same over the train
    split, per family (test split), the IQM beside it, and the failure counts (test split)."""
    p.statistic = "mean"

    def runs(tasks: Any) -> list[np.ndarray]:
        return [
            np.array([s["score"] for s in p.tasks[t.name].per_seed]) / scoring.NORMALISER
            for t in tasks
            if t.name in p.tasks
        ]

    def estimate(tasks: Any) -> dict[str, Any]:
        r = runs(tasks)
        if not r:
            return {"score": None, "ci95": [None, None], "iqm": None, "runs": 0}
        mean, (lo, hi) = scoring.interval_estimate(r, "mean")
        return {
            "score": scoring.NORMALISER * mean,
            "ci95": [scoring.NORMALISER * lo, scoring.NORMALISER * hi],
            "iqm": scoring.NORMALISER * scoring.iqm(np.concatenate(r)),
            "runs": int(sum(len(x) for x in r)),
        }

    for split in SPLITS:
        p.splits[split] = estimate(suite.split(split))
    test = suite.split("test")
    head = p.splits["test"]
    if head["runs"]:
        p.score, p.ci95, p.iqm = head["score"], tuple(head["ci95"]), head["iqm"] / scoring.NORMALISER
    for family in FAMILIES:
        tasks = [t for t in test if t.family == family and t.name in p.tasks]
        if tasks:
            est = estimate(tasks)
            p.families[family] = {"score": est["score"], "ci95": est["ci95"], "runs": est["runs"]}
    rows = [r for t in test for r in rows_of_task.get(t.name, [])]
    p.split_runs = sum(r["splits"] > 0 for r in rows)
    p.airborne_runs = sum((r.get("airborne_rounds") or 0) > 0 for r in rows)
    p.deadlock_runs = sum(r["deadlock_round"] is not None for r in rows)
    p.livelock_runs = sum(r.get("livelock_round") is not None for r in rows)
    p.failure_rate = sum(scoring.failed(r) for r in rows) / len(rows) if rows else float("nan")


def _matrix(suite: Suite, p: PolicyResult) -> np.ndarray:
    """(seeds, tasks) normalised scores of a complete policy over the headline tasks."""
    return np.array(
        [[s["score"] / scoring.NORMALISER for s in p.tasks[t.name].per_seed] for t in headline_tasks(suite)]
    ).T


def _fmt(x: float | None, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


def _ci(ci: tuple[float, float], digits: int = 1) -> str:
    return f"[{_fmt(ci[0], digits)}, {_fmt(ci[1], digits)}]"


def _rank(i: int, p: PolicyResult) -> str:
    return str(i + 1) if p.complete else f"({i + 1})"


def _runners(p: PolicyResult) -> str:
    text = "+".join(p.runners)
    if p.runners_agree is True:
        text += f" (identical on {p.runners_compared} cells)"
    elif p.runners_agree is False:
        text += f" (DIFFER on {len(p.runners_disagree)} of {p.runners_compared} cells)"
    return text


def _p_next(p: PolicyResult) -> str:
    if p.p_improve_next is None:
        return "-"
    pt, lo, hi = p.p_improve_next
    return f"{pt:.2f} [{lo:.2f}, {hi:.2f}]"


def _coverage(board: Board, p: PolicyResult) -> str:
    total = sum(len(t.seeds) for t in board.suite.tasks)
    return f"{p.runs}/{total}"


def _columns(rows: list[list[str]], left: tuple[int, ...]) -> list[str]:
    widths = [max(len(row[c]) for row in rows) for c in range(len(rows[0]))]
    return [
        "  ".join(
            cell.ljust(w) if j in left else cell.rjust(w)
            for j, (cell, w) in enumerate(zip(row, widths, strict=True))
        ).rstrip()
        for row in rows
    ]


def _pct(x: float | None) -> str:
    return "-" if x is None or math.isnan(x) else f"{x:.1%}"


def _lineage_text(p: PolicyResult) -> str:
    kind = p.lineage.get("kind", "unknown")
    seeded = p.lineage.get("seeded_from") or []
    return kind + (f" ({', '.join(Path(s).stem for s in seeded)})" if seeded else "")


#: the ranking's columns under the v2 law
V2_HEADER = [
    "#", "policy", "score", "95% CI", "IQM", "train", "failed", "split", "airborne", "deadlock",
    "livelock", "runs", "P(>next)", "lineage",
]  # fmt: skip


def _v2_row(board: Board, i: int, p: PolicyResult) -> list[str]:
    """One policy's ranking row under the v2 law (test split; failure counts of its runs)."""
    return [
        _rank(i, p),
        p.policy,
        _fmt(p.score),
        _ci(p.ci95),
        _fmt(p.splits["test"]["iqm"]),
        _fmt(p.splits["train"]["score"]),
        _pct(p.failure_rate),
        str(p.split_runs),
        str(p.airborne_runs),
        str(p.deadlock_runs),
        str(p.livelock_runs),
        _coverage(board, p),
        _p_next(p),
        _lineage_text(p),
    ]


def _family_rows(board: Board) -> list[list[str]]:
    """family x policy: the score over the test split's tasks of each family, with its interval."""
    rows = [["family", *[p.policy for p in board.policies]]]
    for family in FAMILIES:
        if not any(family in p.families for p in board.policies):
            continue
        rows.append(
            [family]
            + [
                f"{_fmt(p.families[family]['score'])} {_ci(tuple(p.families[family]['ci95']), 0)}"
                if family in p.families
                else "-"
                for p in board.policies
            ]
        )
    return rows


def format_table(board: Board) -> str:
    """The ranked table as plain text (``ca-env bench show``): the ranking, then task x policy."""
    suite = board.suite
    if suite.has_splits:
        out = [
            f"suite {suite.version} (hash {suite.hash}), {board.rows} rows; score = 100 x mean of normalised "
            f"run scores over the test split ({len(suite.split('test'))} tasks; a failed run, split or "
            f"airborne, scores {scoring.FAIL_SCORE:g}), 95% stratified bootstrap CI; train = the same "
            "over the train split; failed/split/airborne/deadlock/livelock: test runs; (n) = incomplete"
        ]
        out += _columns(
            [V2_HEADER] + [_v2_row(board, i, p) for i, p in enumerate(board.policies)], left=(1, 13)
        )
        out += ["", "score per family (test split):"]
        out += _columns(_family_rows(board), left=(0,))
        out += ["", "mean score per task over its seeds (95% CI in `--json` and LEADERBOARD.md):"]
        names = [p.policy for p in board.policies]
        rows = [["task", "split", *names]]
        for t in suite.tasks:
            rows.append(
                [t.name, t.split]
                + [_fmt(p.tasks[t.name].mean) if t.name in p.tasks else "-" for p in board.policies]
            )
        out += _columns(rows, left=(0, 1))
        return "\n".join(out)
    out = [
        f"suite {suite.version} (hash {suite.hash}), {board.rows} rows; score = 100 x IQM of normalised "
        "run scores, 95% stratified bootstrap CI; P(>next) = probability of improvement over the next "
        "rank; (n) = incomplete (a budget: not every seed of every task)"
    ]
    rows = [["#", "policy", "score", "95% CI", "mean", "runs", "P(>next)", "runners"]]
    for i, p in enumerate(board.policies):
        rows.append(
            [
                _rank(i, p),
                p.policy,
                _fmt(p.score),
                _ci(p.ci95),
                _fmt(p.mean),
                _coverage(board, p),
                _p_next(p),
                _runners(p),
            ]
        )
    out += _columns(rows, left=(1, 7))
    out.append("")
    out.append("mean score per task over its seeds (95% CI in `--json` and LEADERBOARD.md):")
    names = [p.policy for p in board.policies]
    rows = [["task", *names]]
    for t in suite.tasks:
        rows.append(
            [t.name] + [_fmt(p.tasks[t.name].mean) if t.name in p.tasks else "-" for p in board.policies]
        )
    out += _columns(rows, left=(0,))
    return "\n".join(out)


def _formula_v2_md() -> str:
    return (
        "```\n"
        "failed   = the robot ever split, or a round ended with no module touching the terrain\n"
        "v_ref    = 1 / (3 h + 1),  h = min(H, mean bounding-box height over the rounds)\n"
        "progress = max(westmost module's displacement / rounds / v_ref, -1)\n"
        "         + pass_score on obstacle tasks (1 - (pass_round - 1) / rounds if the whole robot passed)\n"
        f"score    = {scoring.FAIL_SCORE:g} if failed, else 100 * progress\n"
        f"           (a shape task: at most 0 unless back to W-2..W+2 x H-1..H+1 within {scoring.SHAPE_ROUNDS} rounds of passing)\n"
        "```\n"
        "The westmost module measures the whole robot (stretching earns nothing); the reference is the "
        "caterpillar of the robot's own height (flattening earns nothing); a failed run scores below "
        "`stay` (0) and below every run that did not fail, whatever it gained; a deadlock or livelock "
        "is not a failure (the robot just stops gaining). No cap.\n\n"
        "**Ranking**: `score` = 100 x the *mean* of the normalised run scores (score / 100) over every "
        "seed of every task of the **test** split (held out: no shipped policy was tuned on it); "
        "nothing is trimmed, so every failed run counts. `95% CI`: stratified bootstrap percentile "
        f"interval ({scoring.BOOTSTRAP_REPS} resamples of the seeds within each task, fixed seed). `IQM`: "
        "the interquartile mean of the same runs; `train`: the score over the train split (the tasks "
        "searches and learners may use). `P(>next)`: probability that a test run of this policy beats "
        "one of the next-ranked policy on the same task (Mann-Whitney; ties 1/2)."
    )


def _formula_md() -> str:
    return (
        "```\n"
        "progress = clip(velocity / v_ref, -1, 2)                 (flat tasks)\n"
        "progress = clip(velocity / v_ref, -1, 2) + pass_score    (obstacle tasks)\n"
        "    pass_score = 1 - (pass_round - 1) / rounds  if the whole robot passed, else 0\n"
        "intact   = connected_share * largest_final\n"
        "score    = 100 * progress * intact - 100 * [splits > 0] - 10 * min(splits, 10)\n"
        "```\n"
        "`v_ref = 1/(3h+1)` (the caterpillar's speed on flat ground for robot height h). "
        "One split costs 110 points: a robot that ever falls apart ranks below one that stays whole "
        "and goes nowhere (`stay` scores 0).\n\n"
        "**Ranking** (after Agarwal et al. 2021, *Deep RL at the edge of the statistical precipice*): "
        "a run's normalised score is its cell score / 100 (1.0 = the caterpillar's speed, whole); a "
        "policy's `iqm` is the interquartile mean of all its runs (every seed of every task), `score` "
        f"= 100 x iqm, and `95% CI` a stratified bootstrap percentile interval ({scoring.BOOTSTRAP_REPS} "
        "resamples of the seeds within each task, fixed seed). `P(>next)` is the probability that a "
        "run of this policy beats a run of the next-ranked one on the same task, averaged over tasks "
        "(Mann-Whitney; ties count 1/2). The task tables give the mean over seeds with its bootstrap "
        "interval. `mean` is v0's score (the mean of the task means), kept for comparison."
    )


def write_markdown(board: Board, path: Path, gifs: dict[str, str], command: str) -> None:
    suite = board.suite
    tasks = [t.name for t in suite.tasks]
    lines = [
        f"# Leaderboard: suite {suite.version}",
        "",
        f"Suite `{suite.version}` (task hash `{suite.hash}`), {len(tasks)} tasks, "
        f"{board.rows} stored results. Every policy is evaluated the same way: the paper's random "
        "round-robin (each module observes at its own turn), fixed seeds, a fixed number of rounds per task.",
        "",
        f"Reproduce: `{command}`",
        "",
        "## Ranking",
        "",
    ]
    if suite.has_splits:
        lines += [
            "| " + " | ".join(V2_HEADER) + " |",
            "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
        ]
        lines += ["| " + " | ".join(_v2_row(board, i, p)) + " |" for i, p in enumerate(board.policies)]
        fam = _family_rows(board)
        lines += [
            "",
            "Score per family (test split), 95% CI:",
            "",
            "| " + " | ".join(fam[0]) + " |",
            "|---|" + "---:|" * (len(fam[0]) - 1),
            *["| " + " | ".join(r) + " |" for r in fam[1:]],
        ]
    else:
        lines += [
            "| # | policy | score | 95% CI | mean | runs | P(>next) | runners |",
            "|---|---|---:|---|---:|---:|---|---|",
        ]
        for i, p in enumerate(board.policies):
            lines.append(
                f"| {_rank(i, p)} | {_md(p.policy)} | {_fmt(p.score)} | {_ci(p.ci95)} | {_fmt(p.mean)} | "
                f"{_coverage(board, p)} | {_p_next(p)} | {_runners(p)} |"
            )
    lines += [
        "",
        "(n): not every cell of the suite stored for that policy (a budget, see below); its score is "
        "over the runs stored and is not comparable with the complete rows.",
        "",
    ]
    lines += _budget_md(board)
    lines += [f"![IQM with 95% CI]({PLOT_IQM})", "", f"![performance profiles]({PLOT_PROFILES})", ""]
    lines += ["## Score", "", _formula_v2_md() if suite.has_splits else _formula_md(), ""]
    lines += [
        "## Mean score per task (95% CI)",
        "",
        "| task | " + " | ".join(_md(p.policy) for p in board.policies) + " |",
        "|---|" + "---:|" * len(board.policies),
    ]
    for t in suite.tasks:
        cells = []
        for p in board.policies:
            tr = p.tasks.get(t.name)
            cells.append("-" if tr is None else f"{_fmt(tr.mean)} {_ci(tr.ci95, 0)}")
        lines.append(f"| {t.name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"![velocity against robot height]({PLOT_VELOCITY})",
        "",
        f"![pass rate]({PLOT_PASS})",
        "",
        f"![per-seed scores]({PLOT_SEEDS})",
        "",
    ]
    lines += [
        "## Tasks",
        "",
        "| task | split | family | env id | robot | terrain | rounds | seeds | passed at x >= | top three |",
        "|---|---|---|---|---|---|---:|---|---:|---|",
    ]
    top = top_policies(board)
    for t in suite.tasks:
        gif = f" ([gif]({gifs[t.name]}))" if t.name in gifs else ""
        seeds = f"{t.seeds[0]}-{t.seeds[-1]}" if len(t.seeds) > 3 else ",".join(map(str, t.seeds))
        lines.append(
            f"| {t.name} | {t.split or '-'} | {t.family or '-'} | `{t.env_id}` | {t.shape} | `{t.terrain_spec}` | {t.rounds} | "
            f"{seeds} | {t.pass_x if t.pass_x is not None else '-'} | "
            f"{', '.join(_md(n) for n in top.get(t.name, [])) or '-'}{gif} |"
        )
    lines += [
        "",
        "## Details per task",
        "",
        "velocity: cells east per round; passed: share of seeds whose whole robot passed the obstacle "
        "(mean round when it did); success: share of seeds whole and past the obstacle (flat: at least "
        "half the caterpillar's speed); connected: share of rounds in one piece; splits: mean per run; "
        "largest: largest piece at the end, share of modules; deadlocks / livelocks: seeds that "
        "deadlocked / livelocked; airborne: seeds with a round that ended with no module touching the "
        "terrain; extent: mean final bounding box (width x height); compact: mean final bounding-box "
        "volume / modules (1 = solid).",
        "",
        "| task | policy | mean | 95% CI | velocity | passed | success | connected | splits | largest | deadlocks "
        "| livelocks | airborne | extent | compact |",
        "|---|---|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for t in suite.tasks:
        for p in board.policies:
            tr = p.tasks.get(t.name)
            if tr is None:
                continue
            passed = "-"
            if tr.passed_share is not None:
                passed = f"{tr.passed_share:.0%}" + (f" (r{tr.pass_round:.0f})" if tr.pass_round else "")
            lines.append(
                f"| {t.name} | {_md(p.policy)} | {_fmt(tr.mean)} | {_ci(tr.ci95)} | {tr.velocity:.4f} | {passed} | "
                f"{tr.success_share:.0%} | {tr.connected_share:.3f} | {tr.splits:.1f} | {tr.largest_final:.2f} | "
                f"{tr.deadlocks}/{tr.seeds} | {tr.livelocks}/{tr.seeds} | {tr.airborne}/{tr.seeds} | "
                + (f"{tr.final_extent[0]:.1f} x {tr.final_extent[1]:.1f}" if tr.final_extent else "-")
                + f" | {_fmt(tr.compactness, 2)} |"
            )
    lines += ["", f"![learning curves]({PLOT_CURVES})", ""]
    lines += [
        "## Provenance",
        "",
        f"- commits: {', '.join(f'`{c}`' for c in board.commits) or '-'}",
        f"- hardware: {'; '.join(board.hardware) or '-'}",
        f"- evaluated: {board.dates[0]} .. {board.dates[1]}" if board.dates else "- evaluated: -",
        "- policies (name@content hash: runner = spec): "
        + "; ".join(
            f"{_md(p.key)}: " + ", ".join(f"{r} = `{_md(s)}`" for r, s in p.runners.items())
            for p in board.policies
        ),
        "- evaluators: " + ", ".join(f"{_md(p.policy)}: {'/'.join(p.evaluators)}" for p in board.policies),
        "",
    ]
    path.write_text("\n".join(lines), encoding="utf-8")


def _budget_md(board: Board) -> list[str]:
    """Which policies ran on a budget, and on which tasks and seeds."""
    lines = []
    for p in board.policies:
        if p.complete:
            continue
        tasks = [t for t in board.suite.tasks if t.name in p.tasks]
        seeds = sorted({s["seed"] for t in tasks for s in p.tasks[t.name].per_seed})
        lines.append(
            f"- **{p.policy}** ran on a budget: {len(tasks)} of {len(board.suite.tasks)} tasks "
            f"({', '.join(t.name for t in tasks)}), seeds {', '.join(map(str, seeds))} "
            f"({p.runs} runs; evaluator {'/'.join(p.evaluators)}, median {p.cell_wall_s:.0f} s a cell here)."
        )
    if lines:
        lines = [
            "Budgets (policies that need the exact Python executor are slow to evaluate):",
            "",
            *lines,
            "",
        ]
    return lines


_SORT_JS = """
(function () {
  var table = document.getElementById('leaderboard');
  var body = table.tBodies[0];
  function key(cell) {
    var v = cell.getAttribute('data-value');
    var n = parseFloat(v);
    return isNaN(n) ? v : n;
  }
  function sortBy(col, descending) {
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = key(a.cells[col]), y = key(b.cells[col]);
      if (x === y) return 0;
      if (typeof x === 'number' && typeof y === 'number') return descending ? y - x : x - y;
      return descending ? String(y).localeCompare(String(x)) : String(x).localeCompare(String(y));
    });
    rows.forEach(function (r) { body.appendChild(r); });
    var heads = table.tHead.rows[0].cells;
    for (var i = 0; i < heads.length; i++) heads[i].removeAttribute('aria-sort');
    heads[col].setAttribute('aria-sort', descending ? 'descending' : 'ascending');
    table.setAttribute('data-sorted-by', heads[col].getAttribute('data-key'));
  }
  var heads = table.tHead.rows[0].cells;
  for (var i = 0; i < heads.length; i++) {
    (function (col) {
      heads[col].addEventListener('click', function () {
        var now = heads[col].getAttribute('aria-sort');
        sortBy(col, now !== 'descending');
      });
    })(i);
  }
  sortBy(2, true);
})();
"""

_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: right; }
th { background: #f0f0f0; cursor: pointer; user-select: none; }
th[aria-sort=descending]::after { content: " \\25BC"; }
th[aria-sort=ascending]::after { content: " \\25B2"; }
td.name, th.name { text-align: left; }
td.neg { color: #b00; }
img { max-width: 100%; }
small.ci, td.ci { color: #666; }
.plots figure { margin: 0.5em 0; }
.gifs img { display: block; margin-bottom: 0.3em; image-rendering: pixelated; }
"""


def write_html(board: Board, path: Path, gifs: dict[str, str]) -> None:
    suite = board.suite
    tasks = suite.tasks
    e = html.escape
    head = [
        '<th data-key="rank">#</th>',
        '<th class="name" data-key="policy">policy</th>',
        '<th data-key="score" title="100 x IQM of normalised run scores">score</th>',
        '<th data-key="ci_low" title="95% stratified bootstrap interval">95% CI</th>',
        '<th data-key="mean" title="mean of the task means (v0 score)">mean</th>',
        '<th data-key="runs">runs</th>',
        '<th data-key="p_next" title="probability of improvement over the next rank">P(&gt;next)</th>',
    ]
    head += [f'<th data-key="{e(t.name)}" title="{e(t.description)}">{e(t.name)}</th>' for t in tasks]
    body = []
    for i, p in enumerate(board.policies):
        p_next = p.p_improve_next[0] if p.p_improve_next else -1
        cells = [
            f'<td data-value="{i + 1}">{_rank(i, p)}</td>',
            f'<td class="name" data-value="{e(p.policy)}" title="{e(p.key)}: {e(_runners(p))}">{e(p.policy)}</td>',
            f'<td data-value="{p.score:.6g}" class="{"neg" if p.score < 0 else ""}">{_fmt(p.score)}</td>',
            f'<td data-value="{p.ci95[0]:.6g}" class="ci">{_ci(p.ci95)}</td>',
            f'<td data-value="{p.mean:.6g}">{_fmt(p.mean)}</td>',
            f'<td data-value="{p.runs}">{_coverage(board, p)}</td>',
            f'<td data-value="{p_next:.6g}">{e(_p_next(p))}</td>',
        ]
        for t in tasks:
            tr = p.tasks.get(t.name)
            if tr is None:
                cells.append('<td data-value="-1e9">-</td>')
            else:
                tip = (
                    f"95% CI {_ci(tr.ci95)}, {tr.seeds} seeds, velocity {tr.velocity:.4f}, "
                    f"success {tr.success_share:.0%}, splits {tr.splits:.1f}"
                )
                cls = "neg" if tr.mean < 0 else ""
                cells.append(
                    f'<td data-value="{tr.mean:.6g}" class="{cls}" title="{e(tip)}">{_fmt(tr.mean)}'
                    f'<br><small class="ci">{_ci(tr.ci95, 0)}</small></td>'
                )
        body.append(f'<tr data-policy="{e(p.policy)}">' + "".join(cells) + "</tr>")
    top = top_policies(board)
    gif_html = "".join(
        f'<figure><img src="{e(src)}" alt="{e(name)}" loading="lazy"><figcaption>{e(name)}: '
        f"{e(', '.join(top.get(name, [])))}</figcaption></figure>"
        for name, src in gifs.items()
    )
    plots = "".join(f'<figure><img src="{e(p)}" alt="{e(p)}"></figure>' for p in PLOTS)
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>ca_env leaderboard, suite {e(suite.version)}</title>
<style>{_CSS}</style></head>
<body>
<h1>Leaderboard: suite {e(suite.version)}</h1>
<p>Task hash <code>{e(suite.hash)}</code>, {board.rows} stored results. Random round-robin, fixed seeds, fixed rounds per task.
Score = 100 x the interquartile mean of normalised run scores, with its 95% stratified bootstrap interval; per task: the mean
over seeds and its interval. Click a column to sort. Formula and budgets: <a href="LEADERBOARD.md">LEADERBOARD.md</a>.</p>
<table id="leaderboard"><thead><tr>{"".join(head)}</tr></thead>
<tbody>{"".join(body)}</tbody></table>
<h2>Plots</h2><div class="plots">{plots}</div>
<h2>Top three policies per task (seed {e(str(suite.tasks[0].seeds[0]))})</h2><div class="gifs">{gif_html}</div>
<script>{_SORT_JS}</script>
</body></html>
"""
    path.write_text(page, encoding="utf-8")


def top_policies(board: Board, k: int = 3) -> dict[str, list[str]]:
    """task -> the k policies with the highest mean task score (ties: the better-ranked policy)."""
    out: dict[str, list[str]] = {}
    for t in board.suite.tasks:
        scored = sorted(
            ((-p.tasks[t.name].mean, i, p.policy) for i, p in enumerate(board.policies) if t.name in p.tasks)
        )
        if scored:
            out[t.name] = [name for _, _, name in scored[:k]]
    return out


def best_policies(board: Board) -> dict[str, str]:
    """task -> the policy with the highest mean task score."""
    return {t: names[0] for t, names in top_policies(board, 1).items()}


def _short(name: str) -> str:
    """A legend name: at most 24 characters (the shipped names fit; paths never reach here)."""
    return name if len(name) <= 24 else name[:23] + "~"


#: markers of the plots, combined with the 20 colours of matplotlib's tab20
PLOT_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def policy_styles(names: list[str]) -> dict[str, tuple[int, str]]:
    """A (tab20 colour index, marker) per policy, in board order: distinct colours and markers
    side by side, no pair repeated before 160 policies, so two policies never look alike."""
    k = len(PLOT_MARKERS)
    return {name: (i % 20, PLOT_MARKERS[(i // 20 + i) % k]) for i, name in enumerate(names)}


def write_plots(board: Board, out: Path, curves_dir: Path | None = None) -> list[Path]:
    """The leaderboard's pictures (legends outside the data, short names); returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suite = board.suite
    policies = board.policies
    styles = policy_styles([p.policy for p in policies])
    colors = {name: plt.get_cmap("tab20")(c) for name, (c, _) in styles.items()}
    markers = {name: m for name, (_, m) in styles.items()}
    files = []

    def save(fig: Any, name: str) -> None:
        fig.savefig(out / name, bbox_inches="tight")
        plt.close(fig)
        files.append(out / name)

    # 1. the ranking score with its 95% CI per policy (complete ones solid, budgets hollow)
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(policies) + 1.2), dpi=90)
    for i, p in enumerate(policies):
        y = len(policies) - 1 - i
        centre = p.score / scoring.NORMALISER
        ax.errorbar(
            centre,
            y,
            xerr=[[centre - p.ci95[0] / scoring.NORMALISER], [p.ci95[1] / scoring.NORMALISER - centre]],
            fmt=markers[p.policy],
            mfc=colors[p.policy] if p.complete else "white",
            color=colors[p.policy],
            capsize=4,
        )
    ax.set_yticks(range(len(policies)))
    ax.set_yticklabels([_short(p.policy) + ("" if p.complete else " (budget)") for p in reversed(policies)])
    ax.axvline(0, color="black", linewidth=0.6)
    ax.axvline(1, color="grey", linewidth=0.6, linestyle=":")
    if suite.has_splits:
        ax.set_xlabel(
            "mean normalised run score, test split (1 = caterpillar speed; failed run = -2), 95% CI"
        )
        ax.set_title(f"Suite {suite.version}: ranking score per policy (held-out tasks)")
    else:
        ax.set_xlabel("IQM of normalised run scores (1 = caterpillar speed, whole), 95% CI")
        ax.set_title(f"Suite {suite.version}: interquartile mean per policy")
    save(fig, PLOT_IQM)

    # 2. performance profiles: share of runs above tau
    taus = np.linspace(-2.2, 3.0, 105)
    fig, ax = plt.subplots(figsize=(8, 4), dpi=90)
    for p in policies:
        runs = [np.array([s["score"] for s in tr.per_seed]) / scoring.NORMALISER for tr in p.tasks.values()]
        prof, lo, hi = scoring.performance_profile(runs, taus, reps=300)
        style = "-" if p.complete else "--"
        ax.plot(
            taus,
            prof,
            style,
            color=colors[p.policy],
            marker=markers[p.policy],
            markevery=13,
            label=_short(p.policy),
        )
        ax.fill_between(taus, lo, hi, color=colors[p.policy], alpha=0.15, linewidth=0)
    ax.set_xlabel("normalised score tau")
    ax.set_ylabel("share of runs with score > tau")
    ax.set_title("Performance profiles (95% bands; dashed: budget)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, frameon=False)
    save(fig, PLOT_PROFILES)

    # 3. velocity against robot height on flat ground, beside 1/(3h+1)
    from ca_env.core.world import parse_shape

    flat = [t for t in suite.tasks if t.terrain_spec == "flat" and parse_shape(t.shape).depth == 1]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=90)
    hs = np.array(sorted({parse_shape(t.shape).height for t in flat}))
    if len(hs):
        grid = np.linspace(hs.min(), hs.max(), 100)
        ax.plot(grid, 1 / (3 * grid + 1), color="black", linewidth=1, label="1/(3h+1)")
    for p in policies:
        pts = [(parse_shape(t.shape).height, p.tasks[t.name]) for t in flat if t.name in p.tasks]
        pts = [(h, tr) for h, tr in pts if tr.splits == 0 and tr.velocity > 0]
        if not pts:
            continue
        h = np.array([x for x, _ in pts], dtype=float)
        v = np.array([tr.velocity for _, tr in pts])
        ax.plot(h, v, markers[p.policy], color=colors[p.policy], label=_short(p.policy), alpha=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(hs, [str(h) for h in hs])
    ax.minorticks_off()
    ax.set_xlabel("robot height h (flat ground; 40x20 and 50x20 share h = 20)")
    ax.set_ylabel("mean velocity (cells / round)")
    ax.set_title("Velocity against robot size (runs that never split)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, frameon=False)
    save(fig, PLOT_VELOCITY)

    # 4. pass-rate heatmap, policy x task
    tasks = [t.name for t in suite.tasks]
    grid_v = np.full((len(policies), len(tasks)), np.nan)
    for i, p in enumerate(policies):
        for j, t in enumerate(tasks):
            if t in p.tasks:
                grid_v[i, j] = p.tasks[t].success_share
    fig, ax = plt.subplots(figsize=(0.42 * len(tasks) + 2.5, 0.4 * len(policies) + 2), dpi=90)
    im = ax.imshow(grid_v, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    for i in range(len(policies)):
        for j in range(len(tasks)):
            if not np.isnan(grid_v[i, j]):
                ax.text(j, i, f"{grid_v[i, j]:.0%}".replace("%", ""), ha="center", va="center", fontsize=6)
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels(tasks, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(policies)))
    ax.set_yticklabels([_short(p.policy) for p in policies], fontsize=8)
    ax.set_title("Success rate, % of seeds (whole and past the obstacle; flat: >= half caterpillar speed)")
    fig.colorbar(im, ax=ax, fraction=0.02, pad=0.01)
    save(fig, PLOT_PASS)

    # 5. per-seed distribution per task (a bimodal policy shows as two clusters)
    cols = 5
    rows_n = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(3.0 * cols, 2.2 * rows_n), dpi=80, sharey=True)
    jitter = np.random.default_rng(0)
    for ax, t in zip(np.ravel(axes), tasks, strict=False):
        for i, p in enumerate(policies):
            if t not in p.tasks:
                continue
            vals = np.array([s["score"] for s in p.tasks[t].per_seed]) / scoring.NORMALISER
            ax.scatter(
                i + jitter.uniform(-0.25, 0.25, len(vals)),
                vals,
                s=8,
                color=colors[p.policy],
                alpha=0.7,
                marker=markers[p.policy],
            )
            ax.plot([i - 0.35, i + 0.35], [vals.mean()] * 2, color="black", linewidth=1)
        ax.set_title(t, fontsize=8)
        ax.set_xticks([])
        ax.axhline(0, color="grey", linewidth=0.5)
    for ax in np.ravel(axes)[len(tasks) :]:
        ax.axis("off")
    handles = [
        plt.Line2D(
            [], [], marker=markers[p.policy], linestyle="", color=colors[p.policy], label=_short(p.policy)
        )
        for p in policies
    ]
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    fig.suptitle("Normalised score of every seed (bar: mean over seeds)", fontsize=10)
    fig.tight_layout()
    save(fig, PLOT_SEEDS)

    # 6. learning curves of the shipped checkpoints (committed CSVs beside them)
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=90)
    found = sorted(curves_dir.glob("*.curve.csv")) if curves_dir is not None and curves_dir.is_dir() else []
    for path in found:
        lines = [x for x in path.read_text(encoding="utf-8").splitlines() if x and not x.startswith("#")]
        header = lines[0].split(",")
        data = np.array([[float(v) for v in x.split(",")] for x in lines[1:]])
        steps, vel = data[:, header.index("agent_steps")], data[:, header.index("velocity")]
        ax.plot(steps, vel, label=_short(path.name.removesuffix(".curve.csv")))
    if found:
        ax.set_xlabel("agent steps")
        ax.set_ylabel("training episode velocity (env semantics)")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, frameon=False)
    else:
        ax.text(0.5, 0.5, "no learning-curve CSV committed beside the checkpoints", ha="center", va="center")
        ax.axis("off")
    ax.set_title("Learning curves (the shipping scripts rerun; each CSV's first line says how)")
    save(fig, PLOT_CURVES)
    return files


def trusted_policies(rows: list[dict]) -> set[str]:
    """The policies of ``rows`` whose file (or built-in rule text) still hashes to the digest
    stored in every one of their rows: a database names paths, and re-running a path it names is
    only as safe as the file there, so the report re-runs only what was benchmarked."""
    from ca_env.bench.protocol import policy_digest

    stored: dict[str, set[str]] = defaultdict(set)
    for r in rows:
        stored[r["policy"]].add(r["policy_digest"])
    trusted = set()
    for policy, digests in stored.items():
        path = Path(policy)
        if not path.is_file() and (path.exists() or "/" in policy or "\\" in policy):
            continue  # a directory or a missing path: hashing it would mean loading it
        try:
            if digests == {policy_digest(policy)}:
                trusted.add(policy)
        except (OSError, ValueError):  # gone or unreadable: nothing to re-run
            pass
    return trusted


#: state colours in the GIFs' legend (core.render's palette)
def _legend_items() -> list[tuple[str, tuple[int, int, int]]]:
    from ca_env.core import render

    return [
        ("module", render.COLOR_MODULE),
        ("active (state 1)", render.COLOR_MODULE_ACTIVE),
        ("obstacle", render.COLOR_OBSTACLE),
        ("floor", render.COLOR_FLOOR),
    ]


def _panel_frames(result: Any, cell_px: int, pad: int) -> list[np.ndarray]:
    """Frames of one run, the camera following the robot (its westmost column), same size."""
    from ca_env.core.render import render_rgb

    snaps = result.snapshots
    terrain = result.terrain
    width = max(int(p[:, 0].max() - p[:, 0].min()) for p, _ in snaps) + 1 + 2 * pad
    x_lo = [int(p[:, 0].min()) - pad for p, _ in snaps]
    y_top = max(int(p[:, 1].max()) for p, _ in snaps)
    y_top = max(y_top, max(terrain.max_height_between(x, x + width) for x in x_lo)) + pad
    y_bottom = min(min(int(p[:, 1].min()) for p, _ in snaps) - 1, -2)
    for x in x_lo:  # show pits in view to their bottom
        cols = np.arange(x, x + width)
        for y in range(-1, -12, -1):
            if not terrain.obstacles(cols, np.full_like(cols, y)).all():
                y_bottom = min(y_bottom, y - 1)
    return [
        render_rgb(p, st, terrain, cell_px=cell_px, x_range=(x, x + width), y_range=(y_bottom, y_top + 1))
        for (p, st), x in zip(snaps, x_lo, strict=True)
    ]


def _compose(
    task: Task, names: list[str], panels: list[list[np.ndarray]], rounds: list[int], cell_px: int
) -> list[np.ndarray]:
    """Side-by-side panels with a title, each policy's name, a round counter and a legend."""
    from PIL import Image, ImageDraw

    gap, head, foot = 8, 30, 18
    height = max(f[0].shape[0] for f in panels)
    widths = [f[0].shape[1] for f in panels]
    total_w = sum(widths) + gap * (len(panels) + 1)
    total_w = max(total_w, 420)
    frames = []
    for k, r in enumerate(rounds):
        canvas = Image.new("RGB", (total_w, head + height + foot + 4), (255, 255, 255))
        draw = ImageDraw.Draw(canvas)
        draw.text(
            (gap, 2),
            f"{task.name} ({task.shape}, {task.terrain_spec})  round {r}/{task.rounds}",
            fill=(0, 0, 0),
        )
        x = gap
        for name, frames_p, w in zip(names, panels, widths, strict=True):
            img = frames_p[min(k, len(frames_p) - 1)]
            canvas.paste(Image.fromarray(img), (x, head + height - img.shape[0]))
            fit = max(4, w // 6)  # the default bitmap font is about 6 px a character
            draw.text((x, 16), name if len(name) <= fit else name[: fit - 1] + "~", fill=(0, 0, 0))
            x += w + gap
        lx = gap
        for label, color in _legend_items():
            y = head + height + 4
            draw.rectangle([lx, y, lx + cell_px, y + cell_px], fill=color, outline=(0, 0, 0))
            draw.text((lx + cell_px + 4, y - 1), label, fill=(0, 0, 0))
            lx += cell_px + 10 + 7 * len(label)
        frames.append(np.asarray(canvas))
    return frames


def _render_gif(
    version: str,
    name: str,
    specs: list[str],
    names: list[str],
    seed: int,
    frames: int,
    cell_px: int,
    path: str,
) -> None:
    """Play one task with each policy (its compiled runner when it has one) and write the GIF."""
    from ca_env.bench.protocol import evaluate, resolve_policy
    from ca_env.bench.suite import get_suite
    from ca_env.core.render import save_gif

    task = get_suite(version).task(name)
    every = max(1, task.rounds // frames)
    panels = []
    for spec in specs:
        result = evaluate(resolve_policy(spec), task, seed, snapshot_every=every)
        panels.append(_panel_frames(result, cell_px, pad=3))
    rounds = [0] + [min(task.rounds, every * (i + 1)) for i in range(max(len(f) for f in panels) - 1)]
    save_gif(_compose(task, names, panels, rounds, cell_px), path, fps=6)


def write_gifs(
    board: Board,
    out: Path,
    frames: int = 24,
    cell_px: int = 8,
    cache: Path | None = None,
    workers: int = 1,
    trusted: Collection[str] | None = None,
) -> dict[str, str]:
    """One side-by-side GIF per task of its top three policies on the task's first seed.

    A GIF is deterministic given its policies' identities, the task and the seed: ``gifs/index.json``
    records that key per task, and a GIF whose key is unchanged (here or under ``cache``, e.g.
    the committed leaderboard) is reused, not rendered again. With ``trusted``, a GIF that would
    have to load a policy outside it is not rendered (a database names paths of its choosing).
    """
    import shutil

    gif_dir = out / GIF_DIR
    gif_dir.mkdir(parents=True, exist_ok=True)
    index_path = gif_dir / "index.json"
    index = json.loads(index_path.read_text()) if index_path.is_file() else {}
    cached = {}
    if cache is not None and (cache / GIF_DIR / "index.json").is_file():
        cached = json.loads((cache / GIF_DIR / "index.json").read_text())
    by_name = {p.policy: p for p in board.policies}
    written: dict[str, str] = {}
    jobs: list[tuple] = []
    for name, policy_names in top_policies(board).items():
        task = board.suite.task(name)
        seed = task.seeds[0]
        key = f"{GIF_STYLE}|{board.suite.hash}|{name}|{seed}|{frames}|{cell_px}|" + ",".join(
            by_name[n].key for n in policy_names
        )
        rel = f"{GIF_DIR}/{name}.gif"
        if index.get(name) == key and (out / rel).is_file():
            written[name] = rel
            continue
        if cached.get(name) == key and (cache / rel).is_file() and cache.resolve() != out.resolve():
            shutil.copyfile(cache / rel, out / rel)
            index[name] = key
            written[name] = rel
            continue
        specs = [
            by_name[n].runners.get("rules") or next(iter(by_name[n].runners.values())) for n in policy_names
        ]
        if trusted is not None and not set(specs) <= set(trusted):
            continue
        jobs.append((board.suite.version, name, specs, policy_names, seed, frames, cell_px, str(out / rel)))
        index[name] = key
        written[name] = rel
    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            list(pool.map(_render_gif, *zip(*jobs, strict=True)))
    else:
        for job in jobs:
            _render_gif(*job)
    index_path.write_text(json.dumps(index, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return written


def write_report(
    board: Board,
    out: str | Path,
    command: str,
    gifs: bool = True,
    plots: bool = True,
    trusted: Collection[str] | None = None,
    gif_cache: str | Path | None = None,
    curves_dir: str | Path | None = None,
    workers: int = 1,
) -> list[Path]:
    """Write every leaderboard output under ``out``; returns the files written. The GIFs re-run
    policies: only those in ``trusted`` when given (see :func:`trusted_policies`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    gif_paths = (
        write_gifs(board, out, cache=Path(gif_cache) if gif_cache else None, workers=workers, trusted=trusted)
        if gifs
        else {}
    )
    files += [out / p for p in gif_paths.values()]
    if plots:
        files += write_plots(board, out, Path(curves_dir) if curves_dir else None)
    write_markdown(board, out / "LEADERBOARD.md", gif_paths, command)
    write_html(board, out / "index.html", gif_paths)
    (out / "leaderboard.json").write_text(
        strict_json.dumps(board.as_json(), indent=1, sort_keys=True) + "\n", encoding="utf-8"
    )
    files += [out / "LEADERBOARD.md", out / "index.html", out / "leaderboard.json"]
    return files


# ---------------------------------------------------------------- figures in the READMEs
#: the README blocks generated from leaderboard.json: name -> what they show
DOC_BLOCKS = ("ranking", "learned")
_LEARNED_TASKS = (
    "flat-4x3",
    "flat-8x4",
    "flat-15x6",
    "flat-36x12",
    "flat-3x2",
    "flat-6x3",
    "flat-10x5",
    "flat-20x10",
    "flat-40x20",
    "flat-50x20",
    "bumps-h2",
    "layers-6x3x3",
)


def _block_marks(name: str) -> tuple[str, str]:
    return (
        f"<!-- bench:{name} (generated from leaderboard/leaderboard.json by `make leaderboard`; do not edit) -->",
        f"<!-- /bench:{name} -->",
    )


def doc_block(board: dict[str, Any], name: str) -> str:
    """A Markdown block of leaderboard figures, from the board's JSON (``Board.as_json``)."""
    ranking = board["ranking"]
    suite = f"suite {board['suite']} (`{board['suite_hash']}`)"
    if name == "ranking" and "splits" in board:
        lines = [
            f"Leaderboard, {suite}: score = 100 x the mean of normalised run scores over the "
            f"{len(board['splits']['test'])} held-out test tasks (a run that splits or leaves the ground "
            f"fails and scores {scoring.FAIL_SCORE:g}), 95% stratified bootstrap interval; train = the same over the "
            f"{len(board['splits']['train'])} train tasks; failed = share of test runs that failed; "
            "(n) = a budget, not comparable.",
            "",
            "| # | policy | score | 95% CI | train | failed | lineage | runs |",
            "|---|---|---:|---|---:|---:|---|---:|",
        ]
        total = len(board["tasks"])
        for r in ranking:
            rank = str(r["rank"]) if r["complete"] else f"({r['rank']})"
            runs = f"{r['runs']} ({len(r['tasks'])}/{total} tasks)" if not r["complete"] else str(r["runs"])
            lin = r["lineage"].get("kind", "unknown")
            lines.append(
                f"| {rank} | {r['policy']} | {_fmt(r['score'])} | [{_fmt(r['ci95'][0])}, {_fmt(r['ci95'][1])}] | "
                f"{_fmt(r['splits']['train']['score'])} | {_pct(r['failure_rate'])} | {lin} | {runs} |"
            )
        return "\n".join(lines)
    if name == "ranking":
        lines = [
            f"Leaderboard, {suite}: score = 100 x IQM of normalised run scores, 95% stratified "
            "bootstrap interval; (n) = a budget, not comparable.",
            "",
            "| # | policy | score | 95% CI | runs |",
            "|---|---|---:|---|---:|",
        ]
        total = sum(1 for _ in board["tasks"])
        for r in ranking:
            rank = str(r["rank"]) if r["complete"] else f"({r['rank']})"
            runs = f"{r['runs']} ({len(r['tasks'])}/{total} tasks)" if not r["complete"] else str(r["runs"])
            lines.append(
                f"| {rank} | {_md(r['policy'])} | {r['score']:.1f} | [{r['ci95'][0]:.1f}, {r['ci95'][1]:.1f}] | {runs} |"
            )
        return "\n".join(lines)
    if name == "learned":
        by_name = {r["policy"]: r for r in ranking}
        five = by_name.get("five", {"tasks": {}})
        learned = [r for r in ranking if "checkpoint" in r["runners"]]
        lines = [
            f"Leaderboard, {suite}: per task, mean velocity over the seeds (x the 5-rule set's), "
            "the per-seed range, the mean score with its 95% interval, and splits.",
            "",
            "| policy | task | seeds | velocity (x five) | per-seed velocity | score [95% CI] | runs with a split |",
            "|---|---|---:|---|---|---|---:|",
        ]
        shown = [t for t in _LEARNED_TASKS if t in board["tasks"]]
        for r in learned:
            for t in shown:
                tr = r["tasks"].get(t)
                if tr is None:
                    continue
                vel = [s["velocity"] for s in tr["per_seed"]]
                ref = five["tasks"].get(t)
                ratio = f" ({tr['velocity'] / ref['velocity']:.2f} x)" if ref and ref["velocity"] > 0 else ""
                split = sum(1 for s in tr["per_seed"] if s["splits"] > 0)
                lines.append(
                    f"| {_md(r['policy'])} | {t} | {tr['seeds']} | {tr['velocity']:.4f}{ratio} | "
                    f"{min(vel):.4f} .. {max(vel):.4f} | {tr['mean']:.1f} [{tr['ci95'][0]:.1f}, {tr['ci95'][1]:.1f}] | "
                    f"{split}/{tr['seeds']} |"
                )
        return "\n".join(lines)
    raise KeyError(f"no README block {name!r} (blocks: {', '.join(DOC_BLOCKS)})")


def read_doc_blocks(text: str) -> dict[str, str]:
    """The generated blocks of a Markdown text: name -> body (between the marks)."""
    out = {}
    for name in DOC_BLOCKS:
        begin, end = _block_marks(name)
        if begin in text:
            body = text.split(begin, 1)[1].split(end, 1)[0]
            out[name] = body.strip("\n")
    return out


def update_docs(board: dict[str, Any], paths: list[Path]) -> list[Path]:
    """Rewrite the generated blocks of these Markdown files from the board; returns those changed."""
    changed = []
    for path in paths:
        text = path.read_text(encoding="utf-8")
        new = text
        for name in read_doc_blocks(text):
            begin, end = _block_marks(name)
            head, rest = new.split(begin, 1)
            _, tail = rest.split(end, 1)
            new = f"{head}{begin}\n{doc_block(board, name)}\n{end}{tail}"
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed.append(path)
    return changed
