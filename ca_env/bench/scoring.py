"""Scores of one evaluation (policy x task x seed) from its per-round trace, and the ranking.

Per cell (one seed of one task), from the trace of R rounds:

* ``velocity`` = (centroid x after round R - centroid x at the start) / R  (cells per round, east +)
* ``pass_round``: first round after which every module has x >= the task's ``pass_x``
  (obstacle tasks only; None = never passed)
* ``connected_share``: share of the R rounds that ended with the robot in one piece
* ``splits``: times the robot went from one piece to several (it starts in one piece)
* ``largest_final``: modules in the largest piece after round R, as a share of all modules
* ``deadlock_round``: first round at whose end nothing could move (as the evaluator reports it)

The ranking score of a cell::

    progress = clip(velocity / v_ref, -1, 2)                      (flat tasks)
    progress = clip(velocity / v_ref, -1, 2) + pass_score         (obstacle tasks)
        pass_score = 1 - (pass_round - 1) / R   if passed, else 0
    intact   = connected_share * largest_final
    score    = 100 * progress * intact  -  100 * [splits > 0]  -  10 * min(splits, 10)

``v_ref`` is the task's reference speed ``1 / (3h + 1)`` (the caterpillar's on flat ground). One
split costs 110 points, more than any run can gain on a flat task, so a policy that ever breaks
the robot ranks below one that stays whole and goes nowhere (``stay`` scores 0). Deadlocks cost
nothing by themselves: a deadlocked robot just stops gaining progress.

A policy's score on a task is the mean over the task's seeds; its ranking score is the mean
over the suite's tasks (each task weighs the same).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPLIT_PENALTY = 100.0
PER_SPLIT_PENALTY = 10.0
MAX_COUNTED_SPLITS = 10
PROGRESS_CLIP = (-1.0, 2.0)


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

    def as_dict(self) -> dict:
        return dict(self.__dict__)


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


def score_metrics(m: CellMetrics, v_ref: float, obstacle: bool) -> float:
    return cell_score(
        m.velocity, v_ref, m.rounds, m.connected_share, m.largest_final, m.splits, obstacle, m.pass_round
    )
