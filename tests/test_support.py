"""The support rule: contact with the terrain counted under every setting, enforced under "ground".

The paper's model has no gravity (``support="none"``); ``support="ground"`` refuses a move that
would leave no module touching the floor or an obstacle. The rule sets that comply with the
terrain never end a round airborne, so their runs must not change at all under "ground"; the
flying fixture must be held down.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import ca_env
from ca_env.core import kernels as K
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

FLYER = Path(__file__).parent / "data" / "adversarial" / "flyer.rules"

#: walls, steps and fields for the sets that must be identical under both settings
COURSES = [
    ("five", "10x5", "flat"),
    ("five", "6x3", "flat"),
    ("eight_rulesmd", "10x5", "step:x=12,h=3"),
    ("eight_rulesmd", "6x4", "bumps:x=8,h=2,w=2,gap=6,n=2"),
    ("eight_rulesmd", "8x4", "random:h=3,seed=5,x=10,length=20"),
    ("twentytwo", "6x3", "wall:x=8,h=6,w=2"),
    ("twentytwo", "4x3", "step:x=6,h=5"),
    ("twentytwo", "5x3", "random:h=5,seed=2,x=6,length=16"),
]


@pytest.mark.parametrize("rules,shape,terrain", COURSES)
def test_compliant_sets_are_identical_under_both_support_rules(rules: str, shape: str, terrain: str) -> None:
    runs = {}
    for support in ("none", "ground"):
        sim = Simulator(load_rules(rules), shape=shape, terrain=terrain, batch=4, seed=1, support=support)
        sim.run(600)
        runs[support] = sim
    none, ground = runs["none"], runs["ground"]
    assert np.array_equal(none.world.pos, ground.world.pos)
    assert np.array_equal(none.world.state, ground.world.state)
    for b in range(4):
        assert none.summary(b).airborne_rounds == 0
        assert ground.summary(b).refused_moves == 0
        assert none.summary(b) == ground.summary(b)


def test_the_flyer_leaves_the_ground_and_support_holds_it_down() -> None:
    terrain = "bumps:x=10,h=3,w=1,gap=6,n=1"
    free = Simulator(load_rules(FLYER), shape="6x4", terrain=terrain, seed=0)
    free.run(600)
    s = free.summary()
    assert s.airborne_rounds > 300 and s.first_airborne_round is not None
    assert s.final_min_y >= 3, "it ends above the bump's height, resting on nothing"
    held = Simulator(load_rules(FLYER), shape="6x4", terrain=terrain, seed=0, support="ground")
    held.run(600)
    h = held.summary()
    assert h.airborne_rounds == 0 and h.refused_moves > 0


def test_touching_count_is_what_it_says_after_every_round() -> None:
    sim = Simulator(load_rules(FLYER), shape="5x3", terrain="bumps:x=7,h=2,w=1,gap=4,n=2", batch=3, seed=4)
    for _ in range(200):
        sim.run(1)
        assert np.array_equal(sim.world.stats[:, K.S_TOUCHING], sim.world.touching())


def test_env_support_option_refuses_and_reports(capsys) -> None:
    env = ca_env.make("ca_env/Obstacles-v1", shape="3x2", terrain="flat", support="ground", max_cycles=5)
    obs, infos = env.reset(seed=0)
    info = next(iter(infos.values()))
    assert info["airborne"] is False and info["airborne_rounds"] == 0 and info["refused_moves_total"] == 0
    with pytest.raises(ValueError, match="support must be one of"):
        ca_env.make("ca_env/Locomotion-v1", support="gravity")


def test_cli_simulate_reports_the_v2_keys(capsys) -> None:
    from ca_env.cli import main

    assert main(["simulate", "--rules", str(FLYER), "--shape", "6x4", "--terrain",
                 "bumps:x=10,h=3,w=1,gap=6,n=1", "--rounds", "300", "--json"]) == 0  # fmt: skip
    import json

    out = json.loads(capsys.readouterr().out)
    for key in ("airborne_rounds", "final_min_y", "livelock_round", "deadlock_round", "final_extent"):
        assert key in out
    assert out["airborne_rounds"] > 0 and out["final_min_y"] >= 3
    assert main(["simulate", "--rules", str(FLYER), "--shape", "6x4", "--terrain",
                 "bumps:x=10,h=3,w=1,gap=6,n=1", "--rounds", "300", "--json", "--support", "ground"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert out["airborne_rounds"] == 0 and out["support"] == "ground"


def test_a_toggling_module_is_a_livelock_not_a_deadlock(tmp_path: Path) -> None:
    toggler = Path(__file__).parent / "data" / "adversarial" / "toggler.rules"
    sim = Simulator(load_rules(toggler), shape="4x3", seed=0)
    sim.run(K.LIVELOCK_ROUNDS + 10)
    s = sim.summary()
    assert s.moves == 0 and s.state_changes > 0
    assert s.deadlock_round is None
    assert s.livelock_round == K.LIVELOCK_ROUNDS


def test_the_search_fails_a_candidate_that_leaves_the_ground() -> None:
    from ca_env.search.engine import Course, Weights, screen

    course = Course(shape="6x4", terrain="bumps:x=10,h=3,w=1,gap=6,n=1", rounds=400, seeds=2)
    ev = screen(load_rules(FLYER), [course], Weights())
    assert ev.screen[0]["airborne"] == 2 and not ev.clean


def test_the_search_screens_on_the_train_split_and_refuses_held_out_courses() -> None:
    from ca_env.bench.suite import get_suite
    from ca_env.search import courses_of_tasks, held_out_tasks
    from ca_env.search.engine import Course

    train = courses_of_tasks("train")
    assert len(train) == len(get_suite("v2").split("train"))
    assert held_out_tasks(train) == []
    with pytest.raises(ValueError, match="test split"):
        courses_of_tasks("flat-8x4")
    assert len(courses_of_tasks("flat-8x4", allow_test=True)) == 1
    held = get_suite("v2").task("flat-8x4")
    assert held_out_tasks([Course(shape=held.shape, terrain=held.resolved_terrain())]) == ["flat-8x4"]
