"""One run of the message runtime: build the actors, drive the loop, measure.

``RunConfig`` holds every knob; ``run_messages(cfg)`` returns a plain dict (the JSON of
``ca-env simulate --runtime messages --json``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ca_env.core.rng import PyRng, seed_states
from ca_env.core.terrain import parse_terrain
from ca_env.rulelang import RuleSet, load_rules
from ca_env.runtime import protocol as P
from ca_env.runtime.flood import Flood
from ca_env.runtime.loop import EventLoop
from ca_env.runtime.meta import HOPS_PER_CELL_HOP, MODULES_PER_CELL, MetaCells
from ca_env.runtime.module import PHASE_TIME, Module, compile_rules
from ca_env.runtime.physics import Physics

DEFAULT_TIME_UNIT = 0.01  # seconds per unit of virtual time where time is real (ray_actors)

STAT_KEYS = (
    "lock_waits",
    "lock_timeouts",
    "lease_expiries",
    "lease_aborts",
    "watch_timeouts",
    "act_timeouts",
    "intruders",
    "stale_views",
    "no_helper",
    "aborted_turns",
    "stuck_turns",
    "late_acts",
    "lock_asks_again",
    "noop_turns",
    *PHASE_TIME,
)
STALL_ROUNDS = 10  # `stalled`: no module moved in this many rounds (of live modules' turns)


@dataclass
class RunConfig:
    """One run. Times are in units of the mean per-hop message delay."""

    rules: str = "five"  # five, eight, twentytwo or a .rules path
    shape: str = "10x5"  # WxH (the runtime is 2D: one layer)
    terrain: str = "flat"
    rounds: int = 100  # run until every live module has made this many turns on average
    seed: int = 0
    sync: bool = True  # the local synchronizer (neighbouring turn counts differ by <= 1)
    schedule: str = "async"  # async: random wake-ups; sequential: the core's round-robin order
    sleep_mean: float = 4.0  # mean random sleep between a module's turns
    delay_mean: float = 1.0  # mean per-hop message delay (exponential)
    relay_margin: int = 1  # the flood also travels this many cells beyond the window, to reach
    # modules that touch the window only round its edge
    flood: str = "collapsed"  # collapsed: a sense flood is computed in one step, its hops sampled
    # and counted one by one; hops: one event per hop (the reference; slower, same protocol)
    sense_timeout: float = 30.0  # how long a sense flood collects reports
    lock_timeout: float = 40.0  # wait for one grant / a helper before giving the turn up
    lease: float = 120.0  # a grant not released by then expires
    watch_timeout: float = 150.0  # ask a neighbour a turn behind again after this (never stop
    # waiting; one whose report was lost is asked again after sense_timeout)
    stuck_after: int = 3  # tries given up in a row before one counts as a turn that does nothing
    backoff_mean: float = 6.0  # mean extra sleep after an aborted turn
    loss: float = 0.0  # probability that one hop loses a message
    crash: int = 0  # modules that crash (stop answering) ...
    crash_round: int = 10  # ... once this many rounds are done
    dead_as: str = "module"  # what the rules see in a dead module (its docked neighbours'
    # connectors tell): module (a body that never moves) or obstacle (terrain, gone round as such)
    max_time_factor: float = 10.0  # give up (a deadlock) after rounds * (sleep + 2 sense) * this
    meta: bool = False  # each lattice cell is a 2x2 meta-module (ca_env.runtime.meta)
    log: bool = False  # keep (round, step, module, rule) for each fired rule (sequential only)
    extra: dict = field(default_factory=dict)


def rule_view(rules: RuleSet) -> tuple[list, list[list[tuple[int, int]]], tuple[int, int]]:
    """What a module knows of its rule set: the compiled tests, the cells each rule tests (its
    own cell left out), and the window it senses, locks and synchronizes (the rule window plus
    one cell)."""
    tested = [sorted(o for o in r.cells if o != (0, 0)) for r in rules.rules]
    window = (max(1, rules.radius_x) + 1, max(1, rules.radius_y) + 1)
    return compile_rules(rules), tested, window


class Runtime:
    """The actors, the loop, the physics, and the bookkeeping that no module sees."""

    def __init__(self, cfg: RunConfig, rules: RuleSet | None = None) -> None:
        self.cfg = cfg
        self.rules = rules if rules is not None else load_rules(cfg.rules)
        if cfg.dead_as not in ("module", "obstacle"):
            raise ValueError(f"dead_as must be 'module' or 'obstacle', got {cfg.dead_as!r}")
        if cfg.flood not in ("collapsed", "hops"):
            raise ValueError(f"flood must be 'collapsed' or 'hops', got {cfg.flood!r}")
        self.compiled, self.tested, self.window = rule_view(self.rules)
        parts = [int(v) for v in cfg.shape.lower().split("x")]
        if len(parts) == 3 and parts[2] != 1:
            raise ValueError("the message runtime is 2D: give the shape as WxH")
        self.width, self.height = parts[0], parts[1]
        self.terrain = parse_terrain(cfg.terrain)
        self.physics = Physics.block(self.terrain, self.width, self.height, self.rules.initial_state)
        self.loop = EventLoop(cfg.seed, cfg.delay_mean, cfg.loss, HOPS_PER_CELL_HOP if cfg.meta else 1)
        self.modules = [
            Module(self, i, p, s)
            for i, (p, s) in enumerate(zip(self.physics.pos, self.physics.state, strict=True))
        ]
        self.meta = MetaCells(self.modules) if cfg.meta else None
        self.flood = Flood(cfg.seed, self.window, cfg.relay_margin, len(self.modules))
        self.n = len(self.modules)
        self.live = list(range(self.n))
        self.stats: dict[str, float] = dict.fromkeys(STAT_KEYS, 0)
        self.turns = 0
        self.fired = 0
        self.rule_counts = [0] * len(self.rules.rules)
        self.rounds_done = 0
        self.split_round: int | None = None
        self.splits = 0
        self.components = 1
        self.last_move_round = 0
        self.log: list[tuple[int, int, int, int]] = []
        self.start_x = sum(p[0] for p in self.physics.pos)
        self.crashed: list[int] = []
        self.crashed_on_top = 0
        self.cut_by_crash = False
        self.splits_held_by_dead = 0
        # sequential schedule: the core's random round-robin order, one module at a time
        self._rng = PyRng(seed_states(cfg.seed, 1)[0]) if cfg.schedule == "sequential" else None
        self._order: list[int] = []
        self._step = 0

    # -- called by the modules --------------------------------------------------------------
    def record(self, module: Module, k: int) -> None:
        self.fired += 1
        self.rule_counts[k] += 1
        self.last_move_round = self.rounds_done
        if self.cfg.log:
            self.log.append((self.rounds_done + 1, self._step - 1, module.id, k))

    def turn_done(self, module: Module) -> None:
        self.count_turn()
        self.next_wake(module)

    def count_turn(self) -> None:
        """One more module turn; every ``len(live)`` turns a round ends (splits are counted)."""
        self.turns += 1
        if self.turns % len(self.live) == 0:
            self._end_of_round()

    def next_wake(self, module: Module, backoff: bool = False) -> None:
        loop = self.loop
        if self._rng is not None:  # sequential: an aborted turn ends as a no-op (no retry loop)
            if backoff:
                self.count_turn()
            self._wake_next_in_order()
            return
        delay = loop.rng.expovariate(1.0 / self.cfg.sleep_mean)
        if backoff:
            delay += loop.rng.expovariate(1.0 / self.cfg.backoff_mean)
        loop.call_later(delay, module.wake)

    # -- the schedule -----------------------------------------------------------------------
    def _wake_next_in_order(self) -> None:
        assert self._rng is not None  # the sequential schedule only
        if self._step >= len(self._order):
            self._order = [int(v) for v in self._rng.permutation(self.n)]
            self._step = 0
        m = self.modules[self._order[self._step]]
        self._step += 1
        self.loop.call_later(0.0, m.wake)

    def _end_of_round(self) -> None:
        self.rounds_done += 1
        pieces = self.physics.components(self.live)
        if pieces > 1:
            if self.components == 1:
                self.splits += 1
                if self.crashed and self.physics.components() == 1:
                    self.splits_held_by_dead += 1  # the pieces still hang together through a dead body
            if self.split_round is None:
                self.split_round = self.rounds_done
        self.components = pieces
        cfg = self.cfg
        if cfg.crash and not self.crashed and self.rounds_done >= cfg.crash_round:
            self._crash(cfg.crash)

    def silence(self, i: int) -> None:
        """Module ``i`` stops answering: its actor drops every message, floods pass it by."""
        self.modules[i].crashed = True
        self.flood.crashed[i] = True
        self.physics.kill(i)

    def _crash(self, count: int) -> None:
        """Crash ``count`` random modules: they stop answering and stop moving, bodies stay."""
        victims = self.loop.rng.sample(range(self.n), count)
        for i in victims:
            self.silence(i)
        self.crashed = victims
        # where they died: on the top surface (no body above) the tread's riders must cross them
        at = self.physics.at
        self.crashed_on_top = sum(
            1 for i in victims if (self.physics.pos[i][0], self.physics.pos[i][1] + 1) not in at
        )
        self.live = [i for i in range(self.n) if i not in set(victims)]
        # a crashed module that was a cut vertex leaves the live modules in pieces at once (held
        # only through the dead body): no protocol can prevent that, so it is counted apart
        self.components = self.physics.components(self.live)
        self.cut_by_crash = self.components > 1

    def run(self) -> dict:
        cfg = self.cfg
        if self._rng is not None:
            self._wake_next_in_order()
        else:
            for m in self.modules:
                self.loop.call_later(self.loop.rng.expovariate(1.0 / cfg.sleep_mean), m.wake)
        target = cfg.rounds
        max_time = cfg.rounds * (cfg.sleep_mean + 2 * cfg.sense_timeout) * cfg.max_time_factor
        if self._rng is not None:  # one module at a time: no deadlock to guard against
            max_time = float("inf")
        self.loop.run_until(lambda: self.rounds_done >= target, max_time)
        return self.result()

    def result(self) -> dict:
        cfg = self.cfg
        phys = self.physics
        live = self.live
        rounds = self.turns / len(live) if live else 0.0
        start = self.start_x if not self.crashed else sum(x for x, _ in self._start_positions(live))
        displacement = (sum(phys.pos[i][0] for i in live) - start) / len(live)
        moves = max(1, self.fired)
        loop = self.loop
        out = {
            "runtime": "messages",
            "rules": self.rules.name,
            "shape": f"{self.width}x{self.height}",
            "terrain": self.terrain.spec,
            "seed": cfg.seed,
            "sync": cfg.sync,
            "schedule": cfg.schedule,
            "modules": self.n,
            "rounds": round(rounds, 3),
            "completed": self.rounds_done >= cfg.rounds,
            "virtual_time": round(loop.now, 3),
            "displacement": displacement,
            "velocity": displacement / rounds if rounds else 0.0,
            "velocity_per_time": displacement / loop.now if loop.now else 0.0,
            "moves": self.fired,
            "moves_per_rule": dict(zip(self.rules.rule_names, self.rule_counts, strict=True)),
            "rejected_moves": phys.rejected,
            "splits": self.splits,
            "disconnected_round": self.split_round,
            "components": phys.components(live),
            "module_turns_min": min((self.modules[i].turns for i in live), default=0),
            "module_turns_max": max((self.modules[i].turns for i in live), default=0),
            "stalled_rounds": self.rounds_done - self.last_move_round,
            # no module moved in the last STALL_ROUNDS rounds, while the live ones kept taking
            # turns (a round is len(live) turns, so rounds_done counts only turns taken)
            "stalled": self.rounds_done - self.last_move_round >= STALL_ROUNDS,
            "messages": loop.messages,
            "messages_per_move": loop.messages / moves,
            "messages_by_type": {P.NAMES[k]: v for k, v in sorted(loop.by_kind.items())},
            "lost_messages": loop.lost,
            "lock_waits_per_move": self.stats["lock_waits"] / moves,
            "crashed": len(self.crashed),
            "cut_by_crash": self.cut_by_crash,
            "crashed_on_top": self.crashed_on_top,
            "splits_held_by_dead": self.splits_held_by_dead,
            "components_with_dead": phys.components(),
            "meta": cfg.meta,
            "physical_modules": self.n * (MODULES_PER_CELL if cfg.meta else 1),
            "module_sub_moves": self.meta.sub_moves() if self.meta else self.fired,
            "loss": cfg.loss,
            **{k: round(v, 3) if isinstance(v, float) else v for k, v in self.stats.items()},
        }
        return out

    def _start_positions(self, ids: list[int]) -> list[tuple[int, int]]:
        return [(i % self.width, i // self.width) for i in ids]


def run_messages(cfg: RunConfig, rules: RuleSet | None = None) -> dict:
    """Run the message runtime once; the result dict has the ``--json`` keys."""
    return Runtime(cfg, rules).run()


def config_dict(cfg: RunConfig) -> dict:
    return asdict(cfg)
