"""A slow, obviously-correct reference simulator, written from shared/design/rules.md alone.

It shares nothing with ``ca_env.core.kernels``: the lattice is a dict from position to module
id, legality is a literal reading of the three motion primitives, rules are matched with
``Rule.matches``, and connectivity is a breadth-first search over a set of positions. It has
no window at all (the lattice is unbounded), so it also checks that the fast core's window
re-centring and growth never change what happens.

Only the random schedule is shared with the fast core, so both can run the same trajectory:
``PyRng`` (the pure-Python twin of the compiled stream) seeded by ``seed_states``.

* round-robin: every round ``permutation(N)`` of ``range(N)``; each module in that order tests
  the rules on the current state and makes at most one move.
* async: every round N steps, each a module drawn with ``bounded(N)``.
* sync: every module decides on the round's opening state; ``permutation(N)`` then gives the
  execution order; a decided move that is no longer legal at its turn is skipped (its state
  change, if any, still applies).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from ca_env.core.geometry import EMPTY, MODULE, OBSTACLE
from ca_env.core.rng import PyRng, seed_states
from ca_env.core.simulator import RunSummary
from ca_env.core.terrain import Terrain, parse_terrain
from ca_env.rulelang import RuleSet, load_rules

Pos = tuple[int, int, int]

#: direction index -> (dx, dy), spelled out from the ARCHITECTURE.md convention
#: (0 stay, 1 N, 2 NE, 3 E, 4 SE, 5 S, 6 SW, 7 W, 8 NW), deliberately not imported.
STEP: dict[int, tuple[int, int]] = {
    0: (0, 0),
    1: (0, 1),
    2: (1, 1),
    3: (1, 0),
    4: (1, -1),
    5: (0, -1),
    6: (-1, -1),
    7: (-1, 0),
    8: (-1, 1),
}
SCHEDULERS = ("round-robin", "async", "sync")
#: rounds without a move, while states change, that make a livelock (docs/model: livelock)
LIVELOCK_ROUNDS = 50


def legal(category_at: Callable[[int, int], int], d: int) -> bool:
    """Whether move ``d`` is legal for the module at offset (0, 0), per rules.md "Legal moves".

    ``category_at(dx, dy)`` gives the category of the cell at that offset in the module's layer.
    """
    if d == 0:
        return True

    def is_module(dx: int, dy: int) -> bool:
        return category_at(dx, dy) >= MODULE

    def is_empty(dx: int, dy: int) -> bool:
        return category_at(dx, dy) == EMPTY

    dx, dy = STEP[d]
    if not is_empty(dx, dy):  # never into an obstacle or onto a module
        return False
    if dx == 0 or dy == 0:
        # slide (and concave transition): along a surface of modules on one side
        perpendicular = [(1, 0), (-1, 0)] if dx == 0 else [(0, 1), (0, -1)]
        return any(is_module(nx, ny) and is_module(dx + nx, dy + ny) for nx, ny in perpendicular)
    # convex transition round a pivot at a, via the way past the corner b (both axis steps)
    for a, b in (((dx, 0), (0, dy)), ((0, dy), (dx, 0))):
        if is_module(*a) and is_empty(*b):
            return True
    return False


def flood_components(positions: Iterable[Pos]) -> list[int]:
    """Sizes of the face-connected pieces (4-neighbours in a layer, 6 with layers), largest first."""
    todo = set(positions)
    sizes = []
    while todo:
        start = todo.pop()
        queue = deque([start])
        size = 0
        while queue:
            x, y, z = queue.popleft()
            size += 1
            for n in (
                (x + 1, y, z),
                (x - 1, y, z),
                (x, y + 1, z),
                (x, y - 1, z),
                (x, y, z + 1),
                (x, y, z - 1),
            ):
                if n in todo:
                    todo.remove(n)
                    queue.append(n)
        sizes.append(size)
    return sorted(sizes, reverse=True)


@dataclass
class ReferenceWorld:
    """One world: a terrain plus modules in a dict, no window."""

    terrain: Terrain
    positions: list[Pos]  # module id -> position
    states: list[int]  # module id -> state
    occupied: dict[Pos, int] = field(default_factory=dict)  # position -> module id

    def __post_init__(self) -> None:
        self.occupied = {p: i for i, p in enumerate(self.positions)}
        assert len(self.occupied) == len(self.positions), "two modules share a cell"

    @classmethod
    def block(
        cls, terrain: Terrain, width: int, height: int, depth: int, initial_state: int
    ) -> ReferenceWorld:
        """The start configuration: id = z*W*H + y*W + x, south-west module at (0, 0, 0)."""
        positions = [(x, y, z) for z in range(depth) for y in range(height) for x in range(width)]
        return cls(terrain, positions, [initial_state] * len(positions))

    def category(self, x: int, y: int, z: int) -> int:
        module = self.occupied.get((x, y, z))
        if module is not None:
            return MODULE + self.states[module]
        return OBSTACLE if self.terrain.is_obstacle(x, y) else EMPTY

    def around(self, module: int) -> Callable[[int, int], int]:
        """``category_at(dx, dy)`` relative to a module, in its own layer."""
        x, y, z = self.positions[module]
        return lambda dx, dy: self.category(x + dx, y + dy, z)

    def is_legal(self, module: int, d: int) -> bool:
        return legal(self.around(module), d)

    def legal_mask(self, module: int) -> int:
        return sum(1 << d for d in range(9) if self.is_legal(module, d))

    def move(self, module: int, d: int) -> None:
        """Move a module one step (the caller has checked legality)."""
        x, y, z = self.positions[module]
        dx, dy = STEP[d]
        target = (x + dx, y + dy, z)
        assert target not in self.occupied
        del self.occupied[(x, y, z)]
        self.occupied[target] = module
        self.positions[module] = target

    def components(self) -> list[int]:
        return flood_components(self.positions)

    def touches_terrain(self, p: Pos) -> bool:
        """A module at p touches the terrain: a face neighbour in its layer is floor or obstacle
        (terrain is the same in every layer, so a neighbour in z never is)."""
        x, y, _ = p
        return any(self.terrain.is_obstacle(x + dx, y + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)))

    def touching(self) -> int:
        return sum(self.touches_terrain(p) for p in self.positions)


class ReferenceSim:
    """One world driven by a rule set, move by move, with the same bookkeeping as the Simulator."""

    def __init__(
        self,
        rules: RuleSet | str,
        shape: tuple[int, int, int] | str = (10, 5, 1),
        terrain: Terrain | str = "flat",
        scheduler: str = "round-robin",
        seed: int = 0,
        world_index: int = 0,
        support: str = "none",
    ) -> None:
        self.rules = rules if isinstance(rules, RuleSet) else load_rules(rules)
        assert support in ("none", "ground")
        self.support = support
        if scheduler not in SCHEDULERS:
            raise ValueError(f"unknown scheduler {scheduler!r}")
        self.scheduler = scheduler
        if isinstance(shape, str):
            parts = [int(v) for v in shape.split("x")]
            shape = (parts[0], parts[1], parts[2] if len(parts) > 2 else 1)
        self.terrain = parse_terrain(terrain) if isinstance(terrain, str) else terrain
        self.world = ReferenceWorld.block(self.terrain, *shape, self.rules.initial_state)
        self.n = len(self.world.positions)
        self.rng = PyRng(seed_states(seed, world_index + 1)[world_index])
        self.start_sum_x = sum(p[0] for p in self.world.positions)
        self.rounds = 0
        self.moves = 0
        self.westward = 0
        self.state_changes = 0
        self.skipped = 0
        self.rule_counts = [0] * len(self.rules.rules)
        self.deadlock_round: int | None = None
        self.split_round: int | None = None
        self.connected_rounds = 0
        self.splits = 0
        self.components = 1
        self.largest = self.n
        self.airborne_rounds = 0
        self.first_airborne_round: int | None = None
        self.refused = 0
        self.last_move_round = 0
        self.last_change_round = 0
        self.livelock_round: int | None = None
        #: (round, step in round, module, rule index -- or the direction, for sync)
        self.log: list[tuple[int, int, int, int]] = []

    # -- one module's turn --------------------------------------------------------------------
    def first_rule(self, module: int) -> int:
        return self.rules.first_match(self.world.around(module))

    def refuses(self, module: int, d: int) -> bool:
        """Under support "ground": the move would leave no module touching the terrain."""
        if self.support != "ground" or d == 0:
            return False
        x, y, z = self.world.positions[module]
        dx, dy = STEP[d]
        others = self.world.touching() - self.world.touches_terrain((x, y, z))
        return others + self.world.touches_terrain((x + dx, y + dy, z)) == 0

    def _act(self, module: int, d: int, new_state: int) -> bool:
        """Apply a move and/or a state change and count them; False (nothing done) when the
        support rule refuses the move."""
        if self.refuses(module, d):
            self.refused += 1
            return False
        if new_state >= 0:
            self.world.states[module] = new_state
        if d != 0:
            assert self.world.is_legal(module, d), f"rule proposes an illegal move {d} for {module}"
            self.world.move(module, d)
            self.moves += 1
            self.last_move_round = self.rounds + 1
            if STEP[d][0] < 0:
                self.westward += 1
        elif new_state >= 0:
            self.state_changes += 1
            self.last_change_round = self.rounds + 1
        return True

    def _turn(self, rnd: int, step: int, module: int) -> bool:
        k = self.first_rule(module)
        if k < 0:
            return False
        rule = self.rules.rules[k]
        if not self._act(module, rule.move, rule.set_state):
            return False
        self.rule_counts[k] += 1
        self.log.append((rnd, step, module, k))
        if self.scheduler == "async" and rule.move != 0:
            self._check_connectivity(rnd)  # async: a split is seen after the move that makes it
        return True

    def _check_connectivity(self, rnd: int) -> list[int]:
        sizes = self.world.components()
        if len(sizes) != 1:
            if self.components == 1:
                self.splits += 1
            if self.split_round is None:
                self.split_round = rnd
        self.components = len(sizes)
        self.largest = sizes[0]
        return sizes

    # -- rounds ---------------------------------------------------------------------------------
    def run(self, rounds: int) -> None:
        for _ in range(rounds):
            self.round()

    def round(self) -> None:
        rnd = self.rounds + 1
        if self.scheduler == "round-robin":
            order = self.rng.permutation(self.n)
            fired = sum(self._turn(rnd, step, module) for step, module in enumerate(order))
            deadlocked = fired == 0
        elif self.scheduler == "async":
            fired = sum(self._turn(rnd, step, self.rng.bounded(self.n)) for step in range(self.n))
            deadlocked = fired == 0 and all(self.first_rule(m) < 0 for m in range(self.n))
        else:
            decisions = {}
            for module in range(self.n):
                k = self.first_rule(module)
                if k >= 0:
                    rule = self.rules.rules[k]
                    decisions[module] = (rule.move, rule.set_state)
                    self.rule_counts[k] += 1
            order = self.rng.permutation(self.n)
            for step, module in enumerate(order):
                if module not in decisions:
                    continue
                d, new_state = decisions[module]
                if d != 0 and not self.world.is_legal(module, d):
                    self.skipped += 1
                    d = 0
                    if new_state < 0:
                        continue
                if not self._act(module, d, new_state):
                    if new_state < 0:
                        continue
                    d = 0
                    self._act(module, d, new_state)
                self.log.append((rnd, step, module, d))
            deadlocked = not decisions
        self.rounds = rnd
        if deadlocked and self.deadlock_round is None:
            self.deadlock_round = rnd
        if self.world.touching() == 0:
            self.airborne_rounds += 1
            if self.first_airborne_round is None:
                self.first_airborne_round = rnd
        if (
            self.livelock_round is None
            and self.last_change_round == rnd
            and rnd - self.last_move_round >= LIVELOCK_ROUNDS
        ):
            self.livelock_round = rnd
        if len(self._check_connectivity(rnd)) == 1:
            self.connected_rounds += 1

    # -- results ----------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return np.array(self.world.positions, dtype=np.int64)

    def states(self) -> np.ndarray:
        return np.array(self.world.states, dtype=np.uint8)

    def log_array(self) -> np.ndarray:
        return np.array(self.log, dtype=np.int64).reshape(-1, 4)

    def summary(self) -> RunSummary:
        displacement = float(sum(p[0] for p in self.world.positions) - self.start_sum_x) / self.n
        return RunSummary(
            modules=self.n,
            rounds=self.rounds,
            displacement=displacement,
            velocity=displacement / self.rounds if self.rounds else 0.0,
            moves=self.moves,
            state_changes=self.state_changes,
            westward_moves=self.westward,
            moves_per_rule=dict(zip(self.rules.rule_names, self.rule_counts, strict=True)),
            skipped_moves=self.skipped,
            disconnected_round=self.split_round,
            deadlock_round=self.deadlock_round,
            components=self.components,
            largest_component=self.largest,
            connected_rounds=self.connected_rounds,
            splits=self.splits,
            airborne_rounds=self.airborne_rounds,
            first_airborne_round=self.first_airborne_round,
            livelock_round=self.livelock_round,
            refused_moves=self.refused,
            final_min_y=min(p[1] for p in self.world.positions),
            final_min_x=min(p[0] for p in self.world.positions),
            final_extent=(
                max(p[0] for p in self.world.positions) - min(p[0] for p in self.world.positions) + 1,
                max(p[1] for p in self.world.positions) - min(p[1] for p in self.world.positions) + 1,
            ),
        )


# -- helpers shared by the test files --------------------------------------------------------------


def available_rule_sets() -> list[str]:
    """The shipped rule sets present and loadable in this checkout (twentytwo is being written;
    whether it loads is tested by its own tests, so a half-written file is left out here)."""
    import importlib.resources

    from ca_env.rulelang import RuleFileError

    folder = importlib.resources.files("ca_env.rulesets")
    names = []
    for name in ("five", "eight", "twentytwo"):
        if not (folder / f"{name}.rules").is_file():
            continue
        try:
            load_rules(name)
        except RuleFileError:
            continue
        names.append(name)
    return names


def terrain_specs(width: int):
    """Hypothesis strategy: a terrain spec whose features start east of a robot ``width`` wide."""
    from hypothesis import strategies as st

    @st.composite
    def build(draw) -> str:
        x = width + draw(st.integers(0, 5))
        kind = draw(st.sampled_from(["flat", "step", "wall", "bumps", "stairs", "pits", "random"]))
        h = draw(st.integers(1, 5))
        w = draw(st.integers(1, 3))
        if kind == "flat":
            return "flat"
        if kind == "step":
            return f"step:x={x},h={h}"
        if kind == "wall":
            return f"wall:x={x},h={h},w={w}"
        if kind == "bumps":
            return f"bumps:x={x},h={h},w={w},gap={draw(st.integers(1, 6))},n={draw(st.integers(1, 4))}"
        if kind == "stairs":
            return f"stairs:x={x},h={draw(st.integers(1, 2))},w={w + 1},n={draw(st.integers(1, 4))}"
        if kind == "pits":
            gap, n = draw(st.integers(1, 6)), draw(st.integers(1, 3))
            return f"pits:x={x},d={draw(st.integers(1, 3))},w={w},gap={gap},n={n}"
        return f"random:h={h},seed={draw(st.integers(0, 99))},x={x},length={draw(st.integers(5, 40))}"

    return build()


def assert_same_run(sim, b: int, ref: ReferenceSim) -> None:
    """World b of a fast Simulator ran exactly the reference trajectory (log, state, stats)."""
    from ca_env.core import kernels as K

    logged = int(sim.world.stats[b, K.S_LOGGED])
    assert logged < sim.log.shape[1], "log capacity too small for a full comparison"
    fast_log = sim.logged_moves(b)
    ref_log = ref.log_array()
    if fast_log.shape != ref_log.shape or not (fast_log == ref_log).all():
        first = next(
            (j for j in range(min(len(fast_log), len(ref_log))) if tuple(fast_log[j]) != tuple(ref_log[j])),
            min(len(fast_log), len(ref_log)),
        )
        raise AssertionError(
            f"world {b}: move logs differ at entry {first}: fast "
            f"{fast_log[first].tolist() if first < len(fast_log) else 'end'} vs reference "
            f"{ref_log[first].tolist() if first < len(ref_log) else 'end'} "
            f"(lengths {len(fast_log)} and {len(ref_log)})"
        )
    np.testing.assert_array_equal(sim.world.pos[b], ref.positions(), err_msg=f"world {b} positions")
    np.testing.assert_array_equal(sim.world.state[b], ref.states(), err_msg=f"world {b} states")
    assert sim.summary(b) == ref.summary(), f"world {b}: {sim.summary(b)} != {ref.summary()}"
