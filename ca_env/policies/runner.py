"""The paper's exact semantics for any policy, at the cost of a few batched calls per round.

Under random round-robin (and fully asynchronous scheduling) each module looks at the lattice
*at its own turn*, after the moves of the modules before it. Calling a policy once per turn
would cost N calls a round. Instead every remaining turn of the round is decided in one
batched call on the current state, and the turns are then walked in schedule order: a
decision is executed if nothing in the module's neighbourhood has changed since it was made
(so it is exactly the decision it would have made at its own turn); otherwise the turn is
deferred to the next pass, together with every later turn that could interact with it. Only
turns that cannot influence each other change places, and those commute, so the result is
the one-at-a-time result exactly (``tests/test_executor.py`` checks it against the compiled
rule kernel move by move). Most modules of a robot do not move in a given round, so a round
takes a few passes. Deterministic policies give identical trajectories; a stochastic policy
gets fresh draws for deferred turns (same distribution, different stream).

A policy that declares itself deterministic and ``pure`` (its decision a function of the
module's window alone: learned networks, lookup tables, stay) needs no speculation: its
decisions are remembered per window (:class:`~ca_env.policies.memo.DecisionMemo`) and the round
is played one turn at a time in compiled code (:func:`remembered_turns`), each turn looking its
window up on the lattice as it is at that turn. Only a window never met goes back to Python; the
policy is then asked at once about it and about every later turn's unknown window. Once the
windows a robot meets are known, a round is one compiled call. Stateful policies (``pure`` is
False, the default) and sampled ones keep the speculative passes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numba as nb
import numpy as np

from ca_env.core import kernels as K
from ca_env.core.geometry import DIRECTIONS
from ca_env.core.local import gather_neighbourhoods
from ca_env.core.rng import rng_bounded, rng_permute
from ca_env.core.simulator import SCHEDULERS, RunSummary, summarize
from ca_env.core.step import execute_actions
from ca_env.core.terrain import Terrain
from ca_env.core.world import Shape, WorldBatch
from ca_env.policies.base import Policy
from ca_env.policies.memo import DecisionMemo, memo_find, split_keys, unique_rows, window_key, window_keys
from ca_env.policies.registry import make_policy


@nb.njit(parallel=True, cache=True)
def draw_turns(rng, n, scheduler, turns):
    """The round's turn list per world: a permutation (round-robin) or n uniform draws (async)."""
    for b in nb.prange(rng.shape[0]):
        s = rng[b]
        if scheduler == K.SCHED_ASYNC:
            for t in range(n):
                turns[b, t] = rng_bounded(s, n)
        else:
            for t in range(n):
                turns[b, t] = t
            rng_permute(s, turns[b])


@nb.njit(parallel=True, cache=True)
def speculative_pass(
    cells,
    pos,
    state,
    stats,
    x0,
    y0,
    turns,
    done,
    decision_at,
    moves,
    new_states,
    radius,
    stamp,
    pass_id,
    seen,
    log,
    acted,
    rnd,
    executed,
    async_conn,
):
    """Walk each world's remaining turns in order, executing those whose decision is still valid.

    Every remaining turn was decided on the state at the start of the pass. A turn's decision
    is valid when no cell of its window has been *touched* in this pass: changed by an
    executed turn, or within reach of a deferred one (a deferred turn of a module that has
    been deferred k times may move k cells before it acts). Invalid turns are deferred and
    marked, so later turns that could observe them, or be observed by them, wait as well:
    the order of every pair of interacting turns is kept, and only commuting ones are swapped.
    With ``async_conn`` connectivity is settled after every move, as the async kernel does; then
    no turn is swapped (a pass stops at the first invalid turn), since two moves that commute
    locally, e.g. in different layers, can split and heal the robot in one order and not the other.
    """
    height = stamp.shape[2]
    width = stamp.shape[3]
    for b in nb.prange(turns.shape[0]):
        wpos = np.empty((1, pos.shape[1], 3), dtype=np.int64)
        stack = np.empty(pos.shape[1], dtype=np.int64)
        for i in range(pos.shape[1]):
            seen[b, i] = 0
        for t in range(turns.shape[1]):
            if done[b, t]:
                continue
            i = turns[b, t]
            z = pos[b, i, 2]
            gx = pos[b, i, 0] - x0[b]
            gy = pos[b, i, 1] - y0
            clean = True
            for yy in range(gy - radius, gy + radius + 1):
                for xx in range(gx - radius, gx + radius + 1):
                    if stamp[b, z, yy, xx] == pass_id:
                        clean = False
            if not clean:
                if async_conn:
                    break  # keep the schedule's order exactly: connectivity is read after every move
                seen[b, i] += 1
                reach = seen[b, i]
                for yy in range(max(0, gy - reach), min(height, gy + reach + 1)):
                    for xx in range(max(0, gx - reach), min(width, gx + reach + 1)):
                        stamp[b, z, yy, xx] = pass_id
                continue
            done[b, t] = True
            m = decision_at[b, t]
            executed[m] = True
            d = moves[m]
            s = new_states[m]
            if d == 0 and s < 0:
                continue
            if d != 0 and not K.is_legal(cells, b, z, gx, gy, d):
                stats[b, K.S_SKIPPED] += 1
                d = 0
                if s < 0:
                    continue
            if not K.apply_move(cells, pos, state, stats, x0, y0, b, i, d, s):
                if s < 0:
                    continue  # refused by the support rule: the module stays
                d = 0
                K.apply_move(cells, pos, state, stats, x0, y0, b, i, d, s)
            acted[b] += 1
            stamp[b, z, gy, gx] = pass_id
            if async_conn and d != 0:
                K.check_after_move(cells, pos, x0, y0, stats, b, rnd, wpos, stack)
            stamp[b, z, pos[b, i, 1] - y0, pos[b, i, 0] - x0[b]] = pass_id
            n = stats[b, K.S_LOGGED]
            if n < log.shape[1]:
                log[b, n, 0] = rnd
                log[b, n, 1] = t
                log[b, n, 2] = i
                log[b, n, 3] = d
                stats[b, K.S_LOGGED] = n + 1


@nb.njit(parallel=True, cache=True)
def remembered_turns(
    cells,
    pos,
    state,
    stats,
    x0,
    y0,
    turns,
    next_turn,
    keys,
    values,
    radius,
    log,
    acted,
    rnd,
    async_conn,
    rule_counts,
    count_rules,
    missed,
    missed_module,
    n_missed,
):
    """Play each world's turns from ``next_turn[b]`` on, one at a time, with remembered decisions.

    A turn looks its module's window up in the memo (``keys``, ``values``) on the lattice as it
    is at that turn, so this is the one-at-a-time round itself, with nothing speculative. At the
    first window the memo lacks the world stops (``next_turn[b]`` is that turn) and writes into
    ``missed[b, :n_missed[b]]`` the keys of that window and of every later turn's window, on the
    current lattice, that the memo lacks (``missed_module``: whose window): the policy is then
    asked about all of them at once, and the world goes on from where it stopped.
    """
    side = 2 * radius + 1
    for b in nb.prange(turns.shape[0]):
        wpos = np.empty((1, pos.shape[1], 3), dtype=np.int64)
        stack = np.empty(pos.shape[1], dtype=np.int64)
        key = np.empty(side * side + 2, dtype=np.uint8)
        n_missed[b] = 0
        t = next_turn[b]
        while t < turns.shape[1]:
            i = turns[b, t]
            window_key(cells, pos, x0, y0, b, i, radius, key)
            s = memo_find(keys, values, key)
            if s < 0:
                for u in range(t, turns.shape[1]):
                    j = turns[b, u]
                    out = missed[b, n_missed[b]]
                    window_key(cells, pos, x0, y0, b, j, radius, out)
                    if memo_find(keys, values, out) < 0:
                        missed_module[b, n_missed[b]] = j
                        n_missed[b] += 1
                break
            d = values[s, 0]
            ns = values[s, 1]
            if count_rules and values[s, 2] >= 0:
                rule_counts[b, values[s, 2]] += 1
            t += 1
            if d == 0 and ns < 0:
                continue
            z = pos[b, i, 2]
            gx = pos[b, i, 0] - x0[b]
            gy = pos[b, i, 1] - y0
            if d != 0 and not K.is_legal(cells, b, z, gx, gy, d):
                stats[b, K.S_SKIPPED] += 1
                d = 0
                if ns < 0:
                    continue
            if not K.apply_move(cells, pos, state, stats, x0, y0, b, i, d, ns):
                if ns < 0:
                    continue  # refused by the support rule: the module stays
                d = 0
                K.apply_move(cells, pos, state, stats, x0, y0, b, i, d, ns)
            acted[b] += 1
            if async_conn and d != 0:
                K.check_after_move(cells, pos, x0, y0, stats, b, rnd, wpos, stack)
            n = stats[b, K.S_LOGGED]
            if n < log.shape[1]:
                log[b, n, 0] = rnd
                log[b, n, 1] = t - 1
                log[b, n, 2] = i
                log[b, n, 3] = d
                stats[b, K.S_LOGGED] = n + 1
        next_turn[b] = t


@nb.njit(parallel=True, cache=True)
def finish_round(
    cells, pos, state, x0, y0, stats, tmap, tx0, ty0, rx, ry, check_conn, acted, deadlock_candidate
):
    for b in nb.prange(pos.shape[0]):
        if stats[b, K.S_STATUS] != K.STATUS_OK:
            continue
        n = pos.shape[1]
        wpos = np.empty((1, n, 3), dtype=np.int64)
        stack = np.empty(n, dtype=np.int64)
        if acted[b] == 0 and deadlock_candidate[b] and stats[b, K.S_DEADLOCK] < 0:
            stats[b, K.S_DEADLOCK] = stats[b, K.S_ROUNDS] + 1
        K.end_of_round(cells, pos, state, x0, y0, stats, b, tmap, tx0, ty0, rx, ry, check_conn, wpos, stack)


class PolicyRunner:
    """Drive B worlds with any :class:`~ca_env.policies.Policy` under the paper's semantics.

    Same constructor arguments and summaries as :class:`~ca_env.core.simulator.Simulator`;
    with ``RulePolicy(rules)`` both produce identical trajectories from the same seed.
    ``policy_seed`` seeds the generator handed to stochastic policies. ``seeds`` (instead of
    ``batch`` and ``seed``) gives world b the schedule of a one-world run seeded ``seeds[b]``:
    for a deterministic policy, world b then plays exactly that run.
    """

    def __init__(
        self,
        policy: Policy | str | Path,
        shape: str | Shape = "10x5",
        terrain: str | Terrain = "flat",
        batch: int = 1,
        scheduler: str = "round-robin",
        seed: int = 0,
        check_connectivity: bool = True,
        log_capacity: int = 0,
        policy_seed: int | None = None,
        seeds: Sequence[int] | None = None,
        support: str = "none",
    ) -> None:
        self.policy = policy if isinstance(policy, Policy) else make_policy(str(policy))
        if scheduler not in SCHEDULERS:
            raise ValueError(f"unknown scheduler {scheduler!r} (one of {', '.join(SCHEDULERS)})")
        self.scheduler = scheduler
        self.check_connectivity = check_connectivity
        reach = max(2, self.policy.radius)
        self.world = WorldBatch.create(
            shape,
            terrain,
            batch=batch,
            seed=seed,
            radius=(reach, reach),
            initial_state=self.policy.initial_state,
            seeds=seeds,
            support=support,
        )
        self.support = support
        batch = self.world.batch
        self.rng = np.random.default_rng(seed if policy_seed is None else policy_seed)
        self.rule_names: tuple[str, ...] = getattr(getattr(self.policy, "rules", None), "rule_names", ())
        self.rule_counts = np.zeros((batch, len(self.rule_names)), dtype=np.int64)
        self.log = np.zeros((batch, log_capacity, 4), dtype=np.int64)
        self.policy_calls = 0
        #: decisions by neighbourhood (window + legal mask), for pure deterministic policies: their
        #: rounds run compiled, and only windows never met go back to the policy
        self._memo: DecisionMemo | None = (
            DecisionMemo(self.policy.radius) if self.policy.deterministic and self.policy.pure else None
        )
        self._memo_rules = bool(self.rule_names)
        w = self.world
        self._stamp = np.full(w.cells.shape, -1, dtype=np.int64)
        self._pass_id = 0
        self.policy.reset()

    @property
    def rounds(self) -> int:
        return int(self.world.stats[:, K.S_ROUNDS].min())

    def run(self, rounds: int) -> None:
        """Advance every world by ``rounds`` rounds."""
        if rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        for _ in range(rounds):
            self.round()

    def _decide(self, b_idx: np.ndarray, i_idx: np.ndarray):
        w, r = self.world, self.policy.radius
        obs = np.empty((len(b_idx), 2 * r + 1, 2 * r + 1), dtype=np.uint8)
        legal = np.empty(len(b_idx), dtype=np.int64)
        gather_neighbourhoods(w.cells, w.pos, w.x0, w.y0, b_idx, i_idx, r, obs, legal)
        if self._memo is not None:
            moves, new_states, rules = self._remembered(obs, legal, i_idx)
        else:
            decision = self.policy.act(obs, legal, self.rng)
            self.policy_calls += 1
            moves, new_states, rules = decision.moves, decision.new_states, decision.rules
        return self._checked(b_idx, i_idx, moves, new_states, rules)

    def _remembered(self, obs: np.ndarray, legal: np.ndarray, i_idx: np.ndarray):
        """The decisions of a pure deterministic policy, asking it only about unseen windows."""
        memo = self._memo
        assert memo is not None
        keys = window_keys(obs, legal)
        values, found = memo.find(keys)
        if not found.all():
            self._learn(keys[~found], i_idx[~found])
            values, found = memo.find(keys)
        rules = values[:, 2] if self._memo_rules else None
        return values[:, 0], values[:, 1], rules

    def _learn(self, keys: np.ndarray, modules: np.ndarray) -> None:
        """Ask the policy about the distinct windows among ``keys`` (of ``modules``, for errors)
        and remember its checked answers."""
        memo = self._memo
        assert memo is not None
        keys, first = unique_rows(keys)
        obs, legal = split_keys(keys, self.policy.radius)
        decision = self.policy.act(obs, legal, self.rng)
        self.policy_calls += 1
        modules = modules[first]
        moves, new_states, _ = self._checked(modules, modules, decision.moves, decision.new_states, None)
        rules = np.full(len(keys), -1, dtype=np.int64) if decision.rules is None else decision.rules
        memo.insert(keys, np.stack([moves, new_states, np.asarray(rules, dtype=np.int64)], axis=1))

    def _checked(self, b_idx: np.ndarray, i_idx: np.ndarray, moves, new_states, rules):
        """Validate a policy's answer for the modules (b_idx, i_idx)."""
        moves = np.asarray(moves, dtype=np.int64)
        new_states = np.asarray(new_states, dtype=np.int64)
        if moves.shape != (len(b_idx),) or new_states.shape != (len(b_idx),):
            raise ValueError(
                f"policy {self.policy.name} returned moves {moves.shape} / states {new_states.shape} "
                f"for {len(b_idx)} modules"
            )
        bad = (moves < 0) | (moves >= len(DIRECTIONS))
        if bad.any():
            m = int(np.argmax(bad))
            raise ValueError(
                f"policy {self.policy.name} chose move {moves[m]} for module {i_idx[m]}: not in 0..8"
            )
        if ((new_states < -1) | (new_states >= self.policy.num_states)).any():
            raise ValueError(
                f"policy {self.policy.name} chose a state outside 0..{self.policy.num_states - 1}"
            )
        return moves, new_states, rules

    def _count_rules(self, b_idx: np.ndarray, rules: np.ndarray | None, executed: np.ndarray) -> None:
        """Moves per rule, for rule-set policies: only decisions that were carried out count."""
        if rules is not None and len(self.rule_names):
            fired = executed & (rules >= 0)
            np.add.at(self.rule_counts, (b_idx[fired], rules[fired]), 1)

    def round(self) -> None:
        """One round for every world."""
        w = self.world
        n, batch = w.modules, w.batch
        rnd = self.rounds + 1
        acted = np.zeros(batch, dtype=np.int64)
        if self.scheduler == "sync":
            b_idx = np.repeat(np.arange(batch), n)
            i_idx = np.tile(np.arange(n), batch)
            moves, new_states, rules = self._decide(b_idx, i_idx)
            self._count_rules(b_idx, rules, np.ones(len(b_idx), dtype=np.bool_))
            acted[:] = ((moves != 0) | (new_states >= 0)).reshape(batch, n).sum(axis=1)
            dead = (acted == 0) & self.policy.deterministic
            execute_actions(
                w.cells, w.pos, w.state, w.x0, w.y0, w.rng, w.stats, self.log,
                moves.reshape(batch, n), new_states.reshape(batch, n), w.tmap, w.terrain.x_min,
                w.terrain.y_min, w.radius_x, w.radius_y, self.check_connectivity,
            )  # fmt: skip
            for b in np.flatnonzero(dead & (w.stats[:, K.S_DEADLOCK] < 0)):
                w.stats[b, K.S_DEADLOCK] = w.stats[b, K.S_ROUNDS]
        else:
            turns = np.empty((batch, n), dtype=np.int64)
            draw_turns(w.rng, n, SCHEDULERS[self.scheduler], turns)
            if self._memo is not None:
                self._remembered_round(turns, acted, rnd)
            else:
                self._speculative_round(turns, acted, rnd)
            # a round in which nobody acted is a deadlock only for a deterministic policy
            # (a sampled one may still act next round on the same lattice)
            candidate = np.full(batch, self.policy.deterministic, dtype=np.bool_)
            if self.scheduler == "async":
                candidate = (acted == 0) & self._nothing_applies()
            finish_round(
                w.cells, w.pos, w.state, w.x0, w.y0, w.stats, w.tmap, w.terrain.x_min, w.terrain.y_min,
                w.radius_x, w.radius_y, self.check_connectivity, acted, candidate,
            )  # fmt: skip
        if w.handle_growth():
            self._stamp = np.full(w.cells.shape, -1, dtype=np.int64)

    def _remembered_round(self, turns: np.ndarray, acted: np.ndarray, rnd: int) -> None:
        """The round's turns one at a time in compiled code, on remembered decisions; the policy
        is asked only about the windows met for the first time (all of a stop's at once)."""
        w, memo = self.world, self._memo
        assert memo is not None
        batch, n = turns.shape
        next_turn = np.zeros(batch, dtype=np.int64)
        missed = np.empty((batch, n, memo.key_size), dtype=np.uint8)
        missed_module = np.empty((batch, n), dtype=np.int64)
        n_missed = np.zeros(batch, dtype=np.int64)
        while True:
            remembered_turns(
                w.cells, w.pos, w.state, w.stats, w.x0, w.y0, turns, next_turn, memo.keys, memo.values,
                self.policy.radius, self.log, acted, rnd, self.check_connectivity and self.scheduler == "async",
                self.rule_counts, self._memo_rules, missed, missed_module, n_missed,
            )  # fmt: skip
            if not n_missed.any():
                return
            at = np.arange(n)[None, :] < n_missed[:, None]
            self._learn(missed[at], missed_module[at])

    def _speculative_round(self, turns: np.ndarray, acted: np.ndarray, rnd: int) -> None:
        """The round's turns by speculative passes: every remaining turn decided in one call."""
        w = self.world
        batch, n = turns.shape
        done = np.zeros((batch, n), dtype=np.bool_)
        decision_at = np.zeros((batch, n), dtype=np.int64)
        seen = np.zeros((batch, n), dtype=np.int64)
        while True:
            wb, wt = np.nonzero(~done)
            if len(wb) == 0:
                break
            decision_at[wb, wt] = np.arange(len(wb))
            moves, new_states, rules = self._decide(wb, turns[wb, wt])
            executed = np.zeros(len(wb), dtype=np.bool_)
            self._pass_id += 1
            speculative_pass(
                    w.cells, w.pos, w.state, w.stats, w.x0, w.y0, turns, done, decision_at, moves, new_states,
                    self.policy.radius, self._stamp, self._pass_id, seen, self.log, acted, rnd, executed,
                    self.check_connectivity and self.scheduler == "async",
                )  # fmt: skip
            self._count_rules(wb, rules, executed)

    def _nothing_applies(self) -> np.ndarray:
        """Per world: would no module act if asked now? (Only asked of deterministic policies.)"""
        w = self.world
        if not self.policy.deterministic:
            return np.zeros(w.batch, dtype=np.bool_)
        b_idx = np.repeat(np.arange(w.batch), w.modules)
        i_idx = np.tile(np.arange(w.modules), w.batch)
        if self._memo is not None:
            moves, new_states, _ = self._decide(b_idx, i_idx)
        else:
            r = self.policy.radius
            obs = np.empty((len(b_idx), 2 * r + 1, 2 * r + 1), dtype=np.uint8)
            legal = np.empty(len(b_idx), dtype=np.int64)
            gather_neighbourhoods(w.cells, w.pos, w.x0, w.y0, b_idx, i_idx, r, obs, legal)
            d = self.policy.act(obs, legal, self.rng)
            moves, new_states = np.asarray(d.moves), np.asarray(d.new_states)
        acts = ((moves != 0) | (new_states >= 0)).reshape(w.batch, w.modules)
        return ~acts.any(axis=1)

    def logged_moves(self, b: int = 0) -> np.ndarray:
        """(M, 4) rows (round, turn, module, direction) for world b, in execution order."""
        return self.log[b, : min(self.world.stats[b, K.S_LOGGED], self.log.shape[1])]

    def summary(self, b: int = 0) -> RunSummary:
        return summarize(self.world, b, self.rule_names, self.rule_counts)

    def summaries(self) -> list[RunSummary]:
        return [self.summary(b) for b in range(self.world.batch)]


__all__ = ["PolicyRunner"]
