"""The message runtime: physics agrees with the core, sequential runs agree move by move with
the core's round-robin, asynchronous runs keep the robot whole, every message type is used."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ca_env.cli import main
from ca_env.core import kernels as K
from ca_env.core.simulator import Simulator
from ca_env.core.terrain import parse_terrain
from ca_env.rulelang import load_rules
from ca_env.runtime import protocol as P
from ca_env.runtime.physics import Physics
from ca_env.runtime.runner import RunConfig, Runtime, run_messages


def test_physics_legal_moves_agree_with_the_core_on_every_3x3() -> None:
    """All 3^8 neighbourhoods of empty / obstacle / module round a module: same legal moves."""
    terrain = parse_terrain("flat")
    offsets = [(dx, dy) for dy in (1, 0, -1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0)]
    cells = np.zeros((1, 1, 7, 7), dtype=np.uint8)
    for combo in itertools.product((0, 1, 2), repeat=8):
        cells[:] = 0
        positions = [(3, 10)]
        obstacles = set()
        for (dx, dy), c in zip(offsets, combo, strict=True):
            cells[0, 0, 3 + dy, 3 + dx] = c  # the core grid is indexed [b, z, y, x]
            if c == 2:
                positions.append((3 + dx, 10 + dy))
            elif c == 1:
                obstacles.add((3 + dx, 10 + dy))
        cells[0, 0, 3, 3] = 2
        phys = Physics(terrain, positions, [0] * len(positions))
        phys._solid = {(x, y): (x, y) in obstacles for x in range(2, 5) for y in range(9, 12)}  # test seam
        mask = K.legal_mask(cells, 0, 0, 3, 3)
        for d in range(1, 9):
            assert phys.legal(0, d) == bool(mask >> d & 1), (combo, d)


@pytest.mark.parametrize("flood", ["collapsed", "hops"])
@pytest.mark.parametrize("rules", ["five", "eight", "twentytwo"])
def test_sequential_runtime_agrees_with_core_move_by_move(rules: str, flood: str) -> None:
    """One module active at a time, in the core's round-robin order: the same moves."""
    rounds = 15
    sim = Simulator(load_rules(rules), shape="5x3", seed=3, log_capacity=10000)
    sim.run(rounds)
    cfg = RunConfig(
        rules=rules, shape="5x3", rounds=rounds, seed=3, schedule="sequential", log=True, flood=flood
    )
    rt = Runtime(cfg)
    out = rt.run()
    core_log = [tuple(int(v) for v in row) for row in sim.logged_moves(0)]
    assert rt.log == core_log
    assert [tuple(p) for p in sim.world.pos[0][:, :2].tolist()] == rt.physics.pos
    assert out["splits"] == 0 and out["aborted_turns"] == 0


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 10_000), delay=st.floats(0.2, 3.0), sleep=st.floats(0.5, 20.0))
def test_async_runs_never_split_and_conserve_modules(seed: int, delay: float, sleep: float) -> None:
    cfg = RunConfig(rules="five", shape="4x3", rounds=8, seed=seed, delay_mean=delay, sleep_mean=sleep)
    cfg.sense_timeout = 30.0 * delay
    rt = Runtime(cfg)
    out = rt.run()
    assert out["splits"] == 0
    assert out["rejected_moves"] == 0
    assert len(set(rt.physics.pos)) == 12
    assert out["completed"]


def test_same_seed_same_result() -> None:
    a = run_messages(RunConfig(shape="4x3", rounds=10, seed=5))
    b = run_messages(RunConfig(shape="4x3", rounds=10, seed=5))
    assert a == b


def test_every_protocol_message_type_is_exercised() -> None:
    seen: set[str] = set()
    for cfg in (
        RunConfig(rules="five", shape="4x3", rounds=12, seed=1, meta=True),
        RunConfig(rules="twentytwo", shape="4x3", rounds=12, seed=1),
    ):
        seen |= set(run_messages(cfg)["messages_by_type"])
    assert seen == set(P.NAMES)


def test_faults_crash_and_loss_neither_split_nor_hang() -> None:
    crash = run_messages(RunConfig(shape="5x3", rounds=15, seed=2, crash=1, crash_round=3))
    assert crash["crashed"] == 1 and crash["completed"]
    lossy = run_messages(RunConfig(shape="5x3", rounds=15, seed=2, loss=0.02))
    assert lossy["lost_messages"] > 0 and lossy["completed"] and lossy["splits"] == 0
    assert lossy["lock_timeouts"] + lossy["act_timeouts"] + lossy["watch_timeouts"] > 0


def test_cli_messages_runtime_json_keys(capsys) -> None:
    rc = main(["simulate", "--runtime", "messages", "--shape", "4x3", "--rounds", "5", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("splits", "velocity", "messages_per_move", "lock_waits_per_move", "stalled"):
        assert key in out
    assert out["stalled"] is False
    assert out["backend"] == "asyncio"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_collapsed_flood_reaches_the_modules_the_hop_by_hop_flood_reaches(seed: int) -> None:
    """On a lattice that holds still, with time enough for every report, both floods hear from
    the same modules (a crashed one included, which drops what it is sent), over the same links."""
    heard = {}
    for flood in ("collapsed", "hops"):
        rt = Runtime(RunConfig(shape="7x4", rounds=1, seed=seed, flood=flood, sense_timeout=1e9))
        dead = 7 * 1 + 3  # inside the block: floods must go round it
        rt.silence(dead)
        origin = rt.modules[7 * 2 + 2 + seed]
        origin.wake()
        rt.loop.run_until(lambda: False, max_time=1e8)  # every hop, not the sense time-out
        heard[flood] = set(origin.reports)
        assert dead not in origin.reports
        assert rt.loop.by_kind[P.SENSE] > 0 and rt.loop.by_kind[P.REPORT] > 0
    assert heard["collapsed"] == heard["hops"]


def test_a_crashed_module_is_known_by_its_docked_neighbours_connectors() -> None:
    """A crashed module never reports, but the connectors of the modules docked to it say it is
    dead (Physics.sense), so it is never asked for a lock or waited for: turns go on (no run
    stops short), and a module that cannot finish a turn counts one that does nothing."""
    rt = Runtime(RunConfig(shape="4x3", rounds=1))
    rt.silence(5)  # inside the block: docked to 1, 4, 6 and 9
    for j, face in ((1, 0), (9, 2), (4, 1), (6, 3)):  # FACES order: N, E, S, W
        sensed = rt.physics.sense(j)
        assert sensed[8 + face] == 5 and sensed[12 + face] == 0
    assert all(f in (-1, 1) for f in rt.physics.sense(0)[12:])
    outs = [run_messages(RunConfig(shape="10x5", rounds=40, seed=s, crash=1)) for s in (8, 11)]
    for out in outs:
        assert out["completed"] and out["crashed"] == 1
        assert out["splits_held_by_dead"] <= out["splits"]
    # seed 8: the dead module is on the top surface; the rider that moves onto it is docked to
    # the dead one only, cannot reach anyone, gives up its turns and counts turns doing nothing
    assert outs[0]["stuck_turns"] > 0 and outs[0]["stalled"]
    obstacle = run_messages(RunConfig(shape="10x5", rounds=40, seed=8, crash=1, dead_as="obstacle"))
    assert obstacle["completed"]
    with pytest.raises(ValueError, match="dead_as"):
        Runtime(RunConfig(dead_as="ghost"))


@pytest.mark.parametrize(
    "seed,loss",
    [(75, 0.01), (215, 0.01), (149, 0.01), (1, 0.05), (153, 0.05), (288, 0.05)],
)
def test_lost_messages_do_not_split_the_robot(seed: int, loss: float) -> None:
    """Seeds that split the 10x5 robot under message loss: 75 and 215 at 1% (the synchronizer
    passed over a "laggard" whose WATCH/TICK missed three times, so a turn ran out of
    round-robin order), 1, 153 and 288 at 5% (a lock time-out marked a live module dead), 149
    at 1% (three given-up tries counted as a turn: a matched move dropped) and 153 at 5% again
    (an act timed out on a lost SUPPORT_ACK counted as a turn without its move). At 5% a run
    is slow in virtual time: it need not finish its 40 rounds inside the time limit."""
    out = run_messages(RunConfig(shape="10x5", rounds=40, seed=seed, loss=loss))
    assert out["lost_messages"] > 0 and out["rejected_moves"] == 0
    assert out["completed"] if loss < 0.05 else out["rounds"] >= 30
    assert out["splits"] == 0


def _window_lag_at_lock(cfg: RunConfig, monkeypatch: pytest.MonkeyPatch) -> tuple[int, int]:
    """(lock phases begun, of those with a live module of the window, by the physics' truth,
    that had done fewer turns than the module starting to lock)."""
    from ca_env.runtime import module as M

    rt = Runtime(cfg)
    counts = [0, 0]
    wx, wy = rt.window
    phys = rt.physics
    enter = M.Module._enter

    def checked(self: M.Module, phase: int) -> None:
        if phase == M.LOCKING:
            counts[0] += 1
            x, y = phys.pos[self.id]
            lag = (
                rt.modules[j].turns < self.turns
                and abs(phys.pos[j][0] - x) <= wx
                and abs(phys.pos[j][1] - y) <= wy
                for j in rt.live
            )
            counts[1] += any(lag)
        enter(self, phase)

    monkeypatch.setattr(M.Module, "_enter", checked)
    rt.run()
    return counts[0], counts[1]


def test_no_turn_starts_ahead_of_a_neighbour_under_loss(monkeypatch: pytest.MonkeyPatch) -> None:
    """With 5% of hops lost, no module ever begins to lock (its turn past the synchronizer)
    while a live module of its window has done fewer turns: lost reports are asked for, nobody
    is passed over. Without the synchronizer the same check finds such turns (it can fail)."""
    began, ahead = _window_lag_at_lock(RunConfig(shape="6x4", rounds=15, seed=3, loss=0.05), monkeypatch)
    assert began > 50 and ahead == 0
    nosync = RunConfig(shape="6x4", rounds=15, seed=3, loss=0.05, sync=False)
    began, ahead = _window_lag_at_lock(nosync, monkeypatch)
    assert ahead > 0
