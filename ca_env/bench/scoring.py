"""Scores of one evaluation (policy x task x seed) from its per-round trace, and the ranking.

Per cell (one seed of one task), from the trace of R rounds:

* ``velocity`` = (centroid x after round R - centroid x at the start) / R  (cells per round, east +)
* ``pass_round``: first round after which every module has x >= the task's ``pass_x``
  (obstacle tasks only; None = never passed)
* ``connected_share``: share of the R rounds that ended with the robot in one piece
* ``splits``: times the robot went from one piece to several (it starts in one piece)
* ``largest_final``: modules in the largest piece after round R, as a share of all modules
* ``deadlock_round``: first round at whose end nothing could move (as the evaluator reports it)

Suites v0 and v1 rank by the v1 law below; suite v2 by the v2 law (the section after it).

The v1 ranking score of a cell::

    progress = clip(velocity / v_ref, -1, 2)                      (flat tasks)
    progress = clip(velocity / v_ref, -1, 2) + pass_score         (obstacle tasks)
        pass_score = 1 - (pass_round - 1) / R   if passed, else 0
    intact   = connected_share * largest_final
    score    = 100 * progress * intact  -  100 * [splits > 0]  -  10 * min(splits, 10)

``v_ref`` is the task's reference speed ``1 / (3h + 1)`` (the caterpillar's on flat ground). One
split costs 110 points, more than any run can gain on a flat task, so a policy that ever breaks
the robot ranks below one that stays whole and goes nowhere (``stay`` scores 0). Deadlocks cost
nothing by themselves: a deadlocked robot just stops gaining progress.

A policy's score on a task is the mean over the task's seeds (with a bootstrap interval). Its
ranking score is 100 x the interquartile mean of its normalised run scores (cell score / 100)
over every seed of every task, with a 95 % stratified bootstrap interval (the statistics at
the end of this module): the IQM is robust to a few outlying runs yet uses half of them, and
every task weighs the same because every task of a suite has the same number of seeds. (Until
leaderboard v1 the ranking score was the mean of the task means; the board still shows it as
``mean``.)

The v2 law (suite v2) pays for locomotion of the whole robot on the ground and nothing else:

* a run **fails** when the robot ever splits or ends a round airborne (no module touching the
  terrain); a failed run scores ``FAIL_SCORE`` = -200, below every run that did not fail (those
  score at least -100) and so below ``stay`` (0), whatever it gained;
* progress is the **westmost module's** displacement: the robot has moved as far as its last
  module has, so stretching (the front runs ahead, the rear stays) earns nothing;
* the reference speed is the caterpillar's for the robot's *own* height over the run:
  ``v_ref = 1 / (3 h + 1)`` with ``h = min(H, mean bounding-box height over the rounds)``, so a
  robot that flattens to gain speed is measured against the faster, flatter caterpillar and
  earns nothing for the flattening (a tower is measured against its starting height);
* no upper cap: a policy faster than the caterpillar earns more (no two policies tie at a cap)::

    progress = max(westmost displacement / R / v_ref, -1) + pass_score   (pass_score: as in v1)
    score    = 100 * progress                                   (not failed)
    score    = min(0, 100 * progress) on a "shape" task unless back in shape within SHAPE_ROUNDS
    score    = FAIL_SCORE                                        (failed)

A deadlock or livelock is not a failure: the robot just stops gaining. A policy's v2 score is
100 x the **mean** (never a trimmed mean: every failed run counts) of its normalised run scores
over the ``test`` split, with a 95 % stratified bootstrap interval; the IQM is shown beside it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

SPLIT_PENALTY = 100.0
PER_SPLIT_PENALTY = 10.0
MAX_COUNTED_SPLITS = 10
PROGRESS_CLIP = (-1.0, 2.0)
#: v2: what a failed run (split, or a round ended airborne) scores: below any run that did not fail
FAIL_SCORE = -200.0
#: v2: the lowest progress a run that did not fail is credited with (westward drift)
PROGRESS_FLOOR = -1.0
#: v2: rounds after passing the obstacle within which a "shape" task's robot must be back in shape
#: (a 10x5 caterpillar re-forms its tread in about 3 (W + H) rounds after a bump; 600 is 4x that)
SHAPE_ROUNDS = 600


@dataclass(frozen=True)
class Trace:
    """What the score needs from a run of R rounds, one entry per round (after that round)."""

    start_centroid_x: float
    centroid_x: np.ndarray  # (R,) float64 mean module x
    min_x: np.ndarray  # (R,) int64 westmost module x
    components: np.ndarray  # (R,) int64 face-connected pieces
    largest: np.ndarray  # (R,) int64 modules in the largest piece
    modules: int
    deadlock_round: int | None = None
    moves: int = 0
    max_x: np.ndarray | None = None  # (R,) int64 eastmost module x
    min_y: np.ndarray | None = None  # (R,) int64 lowest module y
    max_y: np.ndarray | None = None  # (R,) int64 highest module y
    start_min_x: int = 0  # westmost module x at the start
    shape: tuple[int, int, int] | None = None  # the start block (W, H, D)
    airborne_rounds: int = 0  # rounds that ended with no module touching the terrain
    first_airborne_round: int | None = None
    livelock_round: int | None = None

    @property
    def rounds(self) -> int:
        return len(self.centroid_x)


@dataclass(frozen=True)
class CellMetrics:
    """Scores of one policy x task x seed (the columns stored per row)."""

    rounds: int
    modules: int
    velocity: float
    displacement: float
    passed: bool
    pass_round: int | None
    connected_share: float
    splits: int
    first_split_round: int | None
    components_final: int
    largest_final: float
    deadlock_round: int | None
    moves: int
    # v2 columns (None in rows stored before them)
    airborne_rounds: int | None = None
    first_airborne_round: int | None = None
    livelock_round: int | None = None
    final_min_y: int | None = None  # the lowest module's y after the last round
    final_width: int | None = None  # the robot's bounding box after the last round
    final_height: int | None = None
    compactness: float | None = None  # bounding-box volume / modules after the last round (1 = solid)
    westmost_displacement: float | None = None  # westmost module x, last round minus start
    mean_height: float | None = None  # bounding-box height, mean over the rounds
    shape_round: int | None = None  # first round from the pass on with the robot back in shape

    def as_dict(self) -> dict:
        return dict(self.__dict__)


#: the columns a v2 row adds to v1's (``CellMetrics`` fields with a None default)
V2_COLUMNS = (
    "airborne_rounds",
    "first_airborne_round",
    "livelock_round",
    "final_min_y",
    "final_width",
    "final_height",
    "compactness",
    "westmost_displacement",
    "mean_height",
    "shape_round",
)


def in_shape(width: np.ndarray, height: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Whether a bounding box of (width, height) is the start block's shape again: W-2..W+2
    wide and H-1..H+1 high (neither a flattened strip nor a tower)."""
    w, h = shape[0], shape[1]
    return (np.abs(np.asarray(width) - w) <= 2) & (np.abs(np.asarray(height) - h) <= 1)


def measure(trace: Trace, pass_x: int | None) -> CellMetrics:
    """Reduce a trace to the per-cell metrics (see the module docstring)."""
    rounds = trace.rounds
    if rounds < 1:
        raise ValueError("a trace needs at least one round")
    comps = np.asarray(trace.components, dtype=np.int64)
    in_pieces = comps > 1
    was_whole = np.concatenate([[True], ~in_pieces[:-1]])
    split_rounds = np.flatnonzero(in_pieces & was_whole) + 1  # 1-based rounds where a split happened
    pass_round = None
    if pass_x is not None:
        hits = np.flatnonzero(np.asarray(trace.min_x) >= pass_x)
        pass_round = int(hits[0]) + 1 if len(hits) else None
    displacement = float(trace.centroid_x[-1] - trace.start_centroid_x)
    v2: dict = {}
    if trace.max_x is not None and trace.min_y is not None and trace.max_y is not None:
        width = np.asarray(trace.max_x) - np.asarray(trace.min_x) + 1
        height = np.asarray(trace.max_y) - np.asarray(trace.min_y) + 1
        depth = trace.shape[2] if trace.shape else 1
        shape_round = None
        if trace.shape is not None and pass_round is not None:
            ok = np.flatnonzero(in_shape(width[pass_round - 1 :], height[pass_round - 1 :], trace.shape))
            shape_round = pass_round + int(ok[0]) if len(ok) else None
        v2 = dict(
            airborne_rounds=int(trace.airborne_rounds),
            first_airborne_round=trace.first_airborne_round,
            livelock_round=trace.livelock_round,
            final_min_y=int(trace.min_y[-1]),
            final_width=int(width[-1]),
            final_height=int(height[-1]),
            compactness=float(width[-1] * height[-1] * depth) / trace.modules,
            westmost_displacement=float(trace.min_x[-1] - trace.start_min_x),
            mean_height=float(height.mean()),
            shape_round=shape_round,
        )
    return CellMetrics(
        rounds=rounds,
        modules=int(trace.modules),
        velocity=displacement / rounds,
        displacement=displacement,
        passed=pass_round is not None,
        pass_round=pass_round,
        connected_share=float((~in_pieces).mean()),
        splits=len(split_rounds),
        first_split_round=int(split_rounds[0]) if len(split_rounds) else None,
        components_final=int(comps[-1]),
        largest_final=float(trace.largest[-1]) / trace.modules,
        deadlock_round=trace.deadlock_round,
        moves=int(trace.moves),
        **v2,
    )


def cell_score(
    velocity: float,
    v_ref: float,
    rounds: int,
    connected_share: float,
    largest_final: float,
    splits: int,
    obstacle: bool,
    pass_round: int | None,
) -> float:
    """The ranking score of one cell (formula in the module docstring)."""
    progress = float(np.clip(velocity / v_ref, *PROGRESS_CLIP))
    if obstacle and pass_round is not None:
        progress += 1.0 - (pass_round - 1) / rounds
    intact = connected_share * largest_final
    penalty = SPLIT_PENALTY * (splits > 0) + PER_SPLIT_PENALTY * min(splits, MAX_COUNTED_SPLITS)
    return 100.0 * progress * intact - penalty


def failed(row: Mapping[str, Any]) -> bool:
    """v2: the run split the robot or ended a round with no module touching the terrain."""
    return row["splits"] > 0 or (row.get("airborne_rounds") or 0) > 0


def cell_score_v2(row: Mapping[str, Any], task: Any) -> float:
    """The v2 score of one run (module docstring): ``row`` holds the CellMetrics columns,
    ``task`` is its :class:`~ca_env.bench.suite.Task` (shape, v_ref, pass_x, family)."""
    if failed(row):
        return FAIL_SCORE
    rounds = row["rounds"]
    height = int(task.shape.split("x")[1])
    h_eff = min(float(height), float(row["mean_height"]))
    v_ref = max(task.v_ref, 1.0 / (3.0 * h_eff + 1.0))
    progress = max(PROGRESS_FLOOR, row["westmost_displacement"] / rounds / v_ref)
    if task.pass_x is not None and row["pass_round"] is not None:
        progress += 1.0 - (row["pass_round"] - 1) / rounds
    score = 100.0 * progress
    if task.family == "shape" and not reshaped(row, task):
        score = min(0.0, score)
    return score


def reshaped(row: Mapping[str, Any], task: Any) -> bool:
    """A "shape" task's goal: past the obstacle and back in shape within SHAPE_ROUNDS rounds."""
    return (
        row["pass_round"] is not None
        and row["shape_round"] is not None
        and row["shape_round"] - row["pass_round"] <= SHAPE_ROUNDS
    )


def run_score(row: Mapping[str, Any], task: Any) -> float:
    """The score of one stored run under its suite's law: v2 for tasks with a split, v1 else."""
    if task.split:
        return cell_score_v2(row, task)
    return cell_score(
        row["velocity"],
        task.v_ref,
        row["rounds"],
        row["connected_share"],
        row["largest_final"],
        row["splits"],
        task.pass_x is not None,
        row["pass_round"],
    )


def score_metrics(m: CellMetrics, v_ref: float, obstacle: bool) -> float:
    return cell_score(
        m.velocity, v_ref, m.rounds, m.connected_share, m.largest_final, m.splits, obstacle, m.pass_round
    )


# ---------------------------------------------------------------- statistics over runs
# After Agarwal et al., "Deep RL at the edge of the statistical precipice" (NeurIPS 2021) and
# their rliable package: the same definitions (scipy's trim_mean at 25 %, a stratified bootstrap
# over runs within each task, percentile intervals, the Mann-Whitney probability of improvement
# averaged over tasks), in numpy so that ``bench show`` needs no pandas/scipy/arch; the test
# ``test_intervals_agree_with_rliable`` compares them with rliable where it is installed.

#: a cell's normalised score is its score / NORMALISER: 1.0 = the caterpillar's speed, whole
NORMALISER = 100.0
IQM_TRIM = 0.25
CI_LEVEL = 0.95
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0  # fixed: the same rows give the same intervals on every machine


def trim_mean(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """scipy.stats.trim_mean(values, 0.25): drop int(0.25 n) values at each end, mean the rest."""
    a = np.sort(np.asarray(values, dtype=np.float64), axis=axis)
    n = a.shape[axis]
    cut = int(IQM_TRIM * n)
    return np.take(a, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def iqm(values: np.ndarray) -> float:
    """Interquartile mean of every value (all runs of all tasks pooled, as rliable's aggregate_iqm)."""
    return float(trim_mean(np.ravel(values)))


def bootstrap_replicates(
    runs_per_task: list[np.ndarray], statistic: str, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> np.ndarray:
    """(reps,) statistic over stratified resamples: each task's runs redrawn with replacement from
    that task's runs only (tasks are fixed, runs are the random part). ``statistic``: iqm | mean."""
    rng = np.random.default_rng(seed)
    parts = []
    for runs in runs_per_task:
        runs = np.asarray(runs, dtype=np.float64)
        parts.append(runs[rng.integers(0, len(runs), size=(reps, len(runs)))])
    sample = np.concatenate(parts, axis=1)  # (reps, all runs)
    if statistic == "iqm":
        return trim_mean(sample, axis=1)
    if statistic == "mean":
        return sample.mean(axis=1)
    raise ValueError(f"statistic must be iqm or mean, got {statistic!r}")


def percentile_interval(replicates: np.ndarray, level: float = CI_LEVEL) -> tuple[float, float]:
    alpha = 100 * (1 - level) / 2
    lo, hi = np.percentile(replicates, [alpha, 100 - alpha])
    return float(lo), float(hi)


def interval_estimate(
    runs_per_task: list[np.ndarray],
    statistic: str = "iqm",
    reps: int = BOOTSTRAP_REPS,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, tuple[float, float]]:
    """Point estimate and 95 % stratified-bootstrap percentile interval of ``statistic``."""
    pooled = np.concatenate([np.asarray(r, dtype=np.float64) for r in runs_per_task])
    point = iqm(pooled) if statistic == "iqm" else float(pooled.mean())
    return point, percentile_interval(bootstrap_replicates(runs_per_task, statistic, reps, seed))


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) averaged over tasks, ties counting one half: (runs, tasks) matrices of one suite."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    gt = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    eq = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(gt + 0.5 * eq))


def probability_of_improvement_interval(
    x: np.ndarray, y: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> tuple[float, tuple[float, float]]:
    """``probability_of_improvement`` with a 95 % interval: runs of X and of Y redrawn
    independently within each task (rliable's StratifiedIndependentBootstrap)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    rng = np.random.default_rng(seed)
    nx, ny = x.shape[0], y.shape[0]
    cols = np.arange(x.shape[1])
    out = np.empty(reps)
    for k in range(reps):
        xs = x[rng.integers(0, nx, size=(nx, x.shape[1])), cols]
        ys = y[rng.integers(0, ny, size=(ny, y.shape[1])), cols]
        out[k] = probability_of_improvement(xs, ys)
    return probability_of_improvement(x, y), percentile_interval(out)


def performance_profile(
    runs_per_task: list[np.ndarray], taus: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Share of runs scoring above each tau (rliable's score distribution), with 95 % bands."""
    pooled = np.concatenate([np.asarray(r, dtype=np.float64) for r in runs_per_task])
    taus = np.asarray(taus, dtype=np.float64)
    profile = (pooled[:, None] > taus[None, :]).mean(axis=0)
    rng = np.random.default_rng(seed)
    parts = [np.asarray(r)[rng.integers(0, len(r), size=(reps, len(r)))] for r in runs_per_task]
    sample = np.concatenate(parts, axis=1)  # (reps, runs)
    boot = (sample[:, :, None] > taus[None, None, :]).mean(axis=1)  # (reps, taus)
    alpha = 100 * (1 - CI_LEVEL) / 2
    lo, hi = np.percentile(boot, [alpha, 100 - alpha], axis=0)
    return profile, lo, hi
