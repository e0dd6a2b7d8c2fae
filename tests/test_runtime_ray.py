"""``--backend ray``: whole runs on Ray give the same result as in-process for the same seed;
``--ray-actors modules``: every module its own actor, a real asynchronous run (skipped without ray)."""

from __future__ import annotations

import argparse
import os

import pytest

from ca_env.cli import main
from ca_env.runtime.cli import config_from_args
from ca_env.runtime.runner import RunConfig, run_messages

ray = pytest.importorskip("ray")


def test_ray_backend_matches_in_process() -> None:
    from ca_env.runtime.ray_backend import run_on_ray

    cfg = RunConfig(shape="4x3", rounds=5, seed=7)
    try:
        remote = run_on_ray([cfg], num_cpus=1)[0]
    finally:
        ray.shutdown()
    assert remote == run_messages(cfg)


def test_modules_as_ray_actors_move_east_whole_and_legally() -> None:
    """3x2, four rounds, each module in its own actor (own process): the run completes, keeps
    its six modules in one piece, moves east, and the physics actor refused no move."""
    from ca_env.runtime.ray_actors import run_on_ray_actors

    # time-outs long against a loaded machine's hop latency (tens to hundreds of ms): a report
    # that misses the sense time-out costs its turn, and with the defaults a busy machine can
    # end the four rounds without a move
    cfg = RunConfig(shape="3x2", rounds=4, seed=1, flood="hops", sense_timeout=120.0, lock_timeout=160.0)
    cfg.lease, cfg.watch_timeout = 480.0, 600.0
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = run_on_ray_actors(cfg, time_unit=0.01)
    finally:
        ray.shutdown()
    assert set(run_messages(RunConfig(shape="3x2", rounds=1, flood="hops"))) <= set(out)
    assert (out["backend"], out["ray_actors"]) == ("ray", "modules")
    assert out["completed"] and out["rounds"] == 4
    assert sum(out["module_turns"]) >= 4 * 6  # the physics counted turns the modules took
    assert len({tuple(p) for p in out["positions"]}) == 6  # conserved: six modules, six cells
    assert out["splits"] == 0 and out["components"] == 1
    assert out["displacement"] > 0 and out["moves"] > 0
    assert out["rejected_moves"] == 0
    assert sorted(a["module"] for a in out["actors"]) == list(range(6))
    pids = {a["pid"] for a in out["actors"]}
    assert len({a["actor_id"] for a in out["actors"]}) == 6 and len(pids) == 6
    assert out["physics_actor"]["pid"] not in pids and os.getpid() not in pids
    assert out["messages_by_type"]["SENSE"] > 0 and out["messages_by_type"]["REPORT"] > 0
    assert out["ray_calls_by_callee"]["modules"] > 0 and out["ray_calls_by_callee"]["physics"] > 0
    assert out["wall_seconds"] > 0


def test_modules_as_ray_actors_need_the_hop_by_hop_flood() -> None:
    from ca_env.runtime.ray_actors import run_on_ray_actors

    with pytest.raises(ValueError, match="flood"):
        run_on_ray_actors(RunConfig(shape="3x2", rounds=1, flood="collapsed"))
    with pytest.raises(ValueError, match="meta"):
        run_on_ray_actors(RunConfig(shape="3x2", rounds=1, flood="hops", meta=True))


def test_cli_ray_actors_flag() -> None:
    """--ray-actors modules picks the hop-by-hop flood unless told, and needs --backend ray."""
    args = argparse.Namespace(
        rules="five", shape="3x2", terrain="flat", rounds=2, seed=0, scheduler="round-robin", flood=None
    )
    assert config_from_args(args).flood == "collapsed"
    args.ray_actors = "modules"
    assert config_from_args(args).flood == "hops"
    args.flood = "collapsed"
    assert config_from_args(args).flood == "collapsed"  # refused later, by run_on_ray_actors
    argv = ["simulate", "--runtime", "messages", "--shape", "3x2", "--rounds", "2", "--ray-actors", "modules"]
    assert main(argv) != 0  # --backend asyncio


def test_a_module_reads_only_its_own_hardware() -> None:
    from ca_env.runtime.ray_actors import Hardware

    hw = Hardware(3, physics=None, calls={"modules": 0, "physics": 0}, latency={})
    for read in (lambda: hw.sense(4), lambda: hw.pos[4], lambda: hw.set_state(4, 1)):
        with pytest.raises(ValueError, match="module 3 reaches only its own hardware, not module 4"):
            read()


def test_hardware_reads_are_a_local_register_the_physics_writes() -> None:
    """A module actor's sensor reads never call the physics actor (they would block its mailbox):
    they read a register; a write that arrives after a newer one is ignored."""
    from ca_env.runtime.ray_actors import Hardware

    calls = {"modules": 0, "physics": 0}
    first = ((2, 0), (0,) * 8 + (-1,) * 4 + (-1,) * 4)
    hw = Hardware(3, physics=None, calls=calls, latency={}, reading=first)
    assert hw.sense(3) == first[1] and hw.pos[3] == (2, 0) and hw.at == {}
    assert calls["physics"] == 0 and hw.reads == 3
    moved = ((3, 0), (0,) * 8 + (4, -1, -1, -1) + (1, -1, -1, -1))
    hw.update(5, moved)
    hw.update(4, first)  # late: an older write
    assert hw.pos[3] == (3, 0) and hw.at == {(3, 1): 4}
    assert calls["physics"] == 0
    with pytest.raises(RuntimeError, match="no hardware reading"):
        Hardware(1, physics=None, calls=calls, latency={}).sense(1)
