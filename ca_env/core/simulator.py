"""Run a rule set on a batch of worlds under one of the schedulers, and report metrics."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ca_env.core import kernels as K
from ca_env.core.limits import check_bytes
from ca_env.core.rules import HasRuleTables, RuleTables, as_tables
from ca_env.core.terrain import Terrain
from ca_env.core.world import Shape, WorldBatch

#: most rounds one world may count (its round counter is an int64, and targets add to it)
MAX_ROUNDS = 2**62
#: seconds one compiled call may take before control comes back to Python (Ctrl-C, progress)
CHUNK_SECONDS = 0.2

SCHEDULERS = {
    "round-robin": K.SCHED_ROUND_ROBIN,
    "async": K.SCHED_ASYNC,
    "sync": K.SCHED_SYNC,
}


@dataclass(frozen=True)
class RunSummary:
    """What happened in one world. Rounds are 1-based; None means "never"."""

    modules: int
    rounds: int
    displacement: float  # centroid x moved east since reset
    velocity: float  # displacement per round
    moves: int
    state_changes: int
    westward_moves: int
    moves_per_rule: dict[str, int]
    skipped_moves: int
    disconnected_round: int | None
    deadlock_round: int | None
    components: int
    largest_component: int
    connected_rounds: int
    splits: int
    airborne_rounds: int  # rounds that ended with no module touching the terrain
    first_airborne_round: int | None
    livelock_round: int | None  # no move for kernels.LIVELOCK_ROUNDS rounds while states changed
    refused_moves: int  # moves the support rule refused
    final_min_y: int  # the lowest module's y after the last round
    final_min_x: int  # the westmost module's x then
    final_extent: tuple[int, int]  # (width, height) of the robot's bounding box then

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class Simulator:
    """A rule set driving B independent worlds (the batch axis RL needs from the start).

    ``rules`` is compiled data (:class:`~ca_env.core.rules.RuleTables`, or a parsed
    :class:`ca_env.rulelang.RuleSet`, which carries them); the core never reads rule files.

    Example:
        >>> from ca_env.rulelang import load_rules
        >>> sim = Simulator(load_rules("five"), shape="10x5", seed=0)
        >>> sim.run(100)
        >>> sim.summary().disconnected_round is None
        True
    """

    def __init__(
        self,
        rules: RuleTables | HasRuleTables,
        shape: str | Shape = "10x5",
        terrain: str | Terrain = "flat",
        batch: int = 1,
        scheduler: str = "round-robin",
        seed: int = 0,
        check_connectivity: bool = True,
        log_capacity: int = 0,
        support: str = "none",
    ) -> None:
        #: what the caller passed (a RuleSet keeps its rules as written for reference code)
        self.rules = rules
        self.tables = tables = as_tables(rules)
        if scheduler not in SCHEDULERS:
            raise ValueError(f"unknown scheduler {scheduler!r} (one of {', '.join(SCHEDULERS)})")
        self.scheduler = scheduler
        self.check_connectivity = check_connectivity
        self.world = WorldBatch.create(
            shape,
            terrain,
            batch=batch,
            seed=seed,
            radius=(max(2, tables.radius_x), max(2, tables.radius_y)),
            initial_state=tables.initial_state,
            support=support,
        )
        self.support = support
        check_bytes(
            batch * max(0, log_capacity) * 32, f"a move log of {log_capacity} entries for {batch} world(s)"
        )
        self.rule_counts = np.zeros((batch, len(tables.rule_names)), dtype=np.int64)
        #: (B, capacity, 4) int64 move log: (round, step in round, module, rule) per fired rule
        self.log = np.zeros((batch, log_capacity, 4), dtype=np.int64)

    @property
    def rounds(self) -> int:
        return int(self.world.stats[:, K.S_ROUNDS].min())

    def run(self, rounds: int, progress: Callable[[int], None] | None = None) -> None:
        """Advance every world by ``rounds`` rounds.

        The compiled kernel runs in chunks of rounds sized to take about :data:`CHUNK_SECONDS`
        each, so Ctrl-C (``KeyboardInterrupt``, raised between chunks: numba does not see it)
        stops a long run within a second, with every world in a consistent state at a round
        boundary (``self.rounds`` says how far it got). ``progress(rounds_done)`` is called
        after each chunk. Chunking does not change the result: all state lives in the arrays."""
        rounds = int(rounds)
        if rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        start = self.rounds
        if rounds > MAX_ROUNDS - int(self.world.stats[:, K.S_ROUNDS].max()):
            raise ValueError(
                f"rounds must be at most {MAX_ROUNDS - start} here (round counters are int64), got {rounds}"
            )
        final = start + rounds
        chunk = 16
        while self.rounds < final:
            began = time.perf_counter()
            self._run_to(min(self.rounds + chunk, final))
            took = time.perf_counter() - began
            if took < CHUNK_SECONDS / 2:
                chunk *= 2
            elif took > CHUNK_SECONDS * 2 and chunk > 1:
                chunk //= 2
            if progress is not None:
                progress(self.rounds - start)

    def _run_to(self, target: int) -> None:
        """Run the kernel until every world has ``target`` rounds, growing windows as asked."""
        w, r = self.world, self.tables
        plan = r.plan
        while True:
            K.run_rule_rounds(
                w.cells,
                w.pos,
                w.state,
                w.x0,
                w.y0,
                w.rng,
                w.stats,
                self.rule_counts,
                self.log,
                target,
                r.forbid,
                r.moves,
                r.set_states,
                r.radius_x,
                r.radius_y,
                SCHEDULERS[self.scheduler],
                self.check_connectivity,
                w.tmap,
                w.terrain.x_min,
                w.terrain.y_min,
                plan.offsets,
                plan.kill,
                np.uint64(plan.all_rules),
                plan.usable,
            )
            if not w.handle_growth():
                break

    def logged_moves(self, b: int = 0) -> np.ndarray:
        """(M, 4) rows (round, step, module, rule) recorded for world b."""
        return self.log[b, : min(self.world.stats[b, K.S_LOGGED], self.log.shape[1])]

    def extent(self, b: int = 0) -> tuple[int, int]:
        """(width, height) of world b's bounding box now (``final_extent`` after a run)."""
        return world_extent(self.world, b)

    def summary(self, b: int = 0) -> RunSummary:
        return summarize(self.world, b, self.tables.rule_names, self.rule_counts)

    def summaries(self) -> list[RunSummary]:
        return [self.summary(b) for b in range(self.world.batch)]


def first_round(value: int | np.integer) -> int | None:
    """A stats "first round" column (deadlock, split, airborne, livelock): None when it never
    happened (stored as -1)."""
    return None if value < 0 else int(value)


def summarize(world: WorldBatch, b: int, rule_names: tuple[str, ...], rule_counts: np.ndarray) -> RunSummary:
    """The RunSummary of world b, read off its stats row."""
    s = world.stats[b]

    def first(column: int) -> int | None:
        return first_round(s[column])

    n = world.modules
    rounds = int(s[K.S_ROUNDS])
    displacement = float(s[K.S_SUM_X] - world.start_sum_x[b]) / n
    return RunSummary(
        modules=n,
        rounds=rounds,
        displacement=displacement,
        velocity=displacement / rounds if rounds else 0.0,
        moves=int(s[K.S_MOVES]),
        state_changes=int(s[K.S_STATE_CHANGES]),
        westward_moves=int(s[K.S_WEST]),
        moves_per_rule={name: int(c) for name, c in zip(rule_names, rule_counts[b], strict=True)},
        skipped_moves=int(s[K.S_SKIPPED]),
        disconnected_round=first(K.S_SPLIT),
        deadlock_round=first(K.S_DEADLOCK),
        components=int(s[K.S_COMPONENTS]),
        largest_component=int(s[K.S_LARGEST]),
        connected_rounds=int(s[K.S_CONNECTED_ROUNDS]),
        splits=int(s[K.S_SPLITS]),
        airborne_rounds=int(s[K.S_AIRBORNE_ROUNDS]),
        first_airborne_round=first(K.S_FIRST_AIRBORNE),
        livelock_round=first(K.S_LIVELOCK),
        refused_moves=int(s[K.S_REFUSED]),
        final_min_y=int(world.pos[b, :, 1].min()),
        final_min_x=int(world.pos[b, :, 0].min()),
        final_extent=world_extent(world, b),
    )


def world_extent(world: WorldBatch, b: int) -> tuple[int, int]:
    """(width, height) of world b's bounding box now."""
    pos = world.pos[b]
    return (
        int(pos[:, 0].max() - pos[:, 0].min()) + 1,
        int(pos[:, 1].max() - pos[:, 1].min()) + 1,
    )
