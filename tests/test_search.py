"""The rule-set search (ca_env/search): genome round trip, edits, screening, verification
feedback, the CLI; small budgets, seconds."""

from __future__ import annotations

import json
import random
from pathlib import Path

from ca_env.cli import main
from ca_env.rulelang import load_rules
from ca_env.search import (
    Course,
    MutationSpace,
    VerifyCase,
    Weights,
    auto_goal,
    load_genome,
    mutate,
    necessity,
    screen,
    search,
)


def test_genome_round_trip_keeps_the_tables() -> None:
    for name in ("five", "eight", "twentytwo"):
        genome = load_genome(name)
        again = genome.compile()
        assert again is not None
        original = load_rules(name)
        assert again.rule_names == original.rule_names
        assert (again.forbid == original.forbid).all()
        assert (again.moves == original.moves).all()
        assert (again.set_states == original.set_states).all()


def test_edits_stay_in_the_space() -> None:
    genome = load_genome("five")
    space = MutationSpace(moves=("E", "SE"), symbols=("?", "."), window=(3, 3))
    rng = random.Random(1)
    by_name = {r.name: r for r in genome.rules}
    for _ in range(50):
        child = mutate(genome, space, rng, {})
        assert len(genome.rules) - 1 <= len(child.rules) <= len(genome.rules) + 1
        for rule in child.rules:
            old = by_name[rule.name.split("_")[0]]  # a clone is named after its original
            if rule.move != old.move:
                assert rule.move in space.moves
            for r_new, r_old in zip(rule.rows, old.rows, strict=True):
                for a, b in zip(r_new, r_old, strict=True):
                    assert a == b or a in space.symbols


def test_course_parse_and_auto_goal() -> None:
    c = Course.parse("4x3@wall:x=6,h=2,w=2@rounds=50@seeds=3@goal=auto@extent=1")
    assert (c.shape, c.terrain, c.rounds, c.seeds, c.extent) == ("4x3", "wall:x=6,h=2,w=2", 50, 3, True)
    assert c.goal == auto_goal("wall:x=6,h=2,w=2") == 10
    assert auto_goal("flat") is None


def test_screen_sees_the_five_rule_split_on_a_wall() -> None:
    rules = load_rules("five")
    ev = screen(rules, [Course("4x3", "flat", rounds=60, seeds=4)], Weights())
    assert ev.clean and ev.screen[0]["velocity"] > 0
    ev = screen(rules, [Course("4x3", "wall:x=6,h=2,w=2", rounds=120, seeds=4, goal=10)], Weights())
    assert not ev.clean


def test_search_feeds_a_counterexample_back() -> None:
    """five on 3x2 splits under async (a verified counterexample): the case moves to the
    front, becomes a course under async, and its rules are focused."""
    genome = load_genome("five")
    cases = [VerifyCase("3x2", "flat", "async")]
    result = search(
        genome,
        [Course("3x2", "flat", rounds=30, seeds=2)],
        cases,
        budget=3,
        max_states=20_000,
        seed=0,
    )
    log = result.as_dict()
    assert any(c["scheduler"] == "async" for c in log["courses"])
    assert log["log"][0]["outcome"] == "base"
    json.dumps(log)


def test_necessity_reports_each_rule() -> None:
    genome = load_genome("five")
    out = necessity(genome, [Course("4x3", "flat", rounds=60, seeds=2)], [])
    assert set(out) == set(load_rules("five").rule_names)
    assert any(out.values())


def test_cli_search_writes_a_loadable_rule_file(tmp_path, capsys) -> None:
    out = tmp_path / "best.rules"
    log = tmp_path / "log.json"
    rc = main(
        [
            "search",
            "--rules",
            "five",
            "--course",
            "4x3@flat@rounds=40@seeds=2",
            "--budget",
            "4",
            "--name",
            "five_found",
            "--out",
            str(out),
            "--log",
            str(log),
            "--quiet",
        ]
    )
    assert rc in (0, 1)
    assert load_rules(str(out)).name == "five_found"
    assert json.loads(log.read_text())["log"]
    summary = json.loads(capsys.readouterr().out)
    assert "best_cost" in summary


def test_a5_repairs_the_seed_716_deadlock() -> None:
    """`ca-env simulate --rules twentytwo_without_a5 --shape 4x3 --terrain wall:x=6,h=6,w=2
    --seed 716` deadlocks at round 76; twentytwo (the same set plus A5) does not, and 3x2 over a
    wall of height 3 is verified deadlock-free where the set without A5 is not."""
    from ca_env.core.simulator import Simulator
    from ca_env.verify import verify

    for name, dead in (("twentytwo_without_a5", 76), ("twentytwo", None)):
        sim = Simulator(load_rules(name), shape="4x3", terrain="wall:x=6,h=6,w=2", seed=716)
        sim.run(400)
        assert sim.summary().deadlock_round == dead
    base = verify("twentytwo_without_a5", "3x2", "wall:x=4,h=3,w=1", max_states=100_000)
    a5 = verify("twentytwo", "3x2", "wall:x=4,h=3,w=1", max_states=100_000)
    assert base.verdicts["deadlock_free"] == "violated"
    assert a5.all_hold


def test_searched_eight_crosses_a_pit_the_reconstruction_splits_in() -> None:
    """The pit-split search's set (shipped as ``eight`` until issue 27, now the flyer fixture: it
    bridges the pit by never stepping down) against the reconstruction (now ``eight`` again)."""
    from ca_env.verify import verify

    flyer = str(Path(__file__).resolve().parent / "data" / "adversarial" / "flyer.rules")
    case = ("3x2", "pits:x=4,d=1,w=2,gap=6,n=1")
    assert verify("eight_rulesmd", *case, max_states=100_000).verdicts["safety"] == "violated"
    assert verify("eight", *case, max_states=100_000).verdicts["safety"] == "violated"
    assert verify(flyer, *case, max_states=100_000).verdicts["safety"] == "holds"


def test_minvel_course_fails_a_slow_set_and_counts_in_necessity() -> None:
    """`@minvel=V`: a course whose mean velocity is below V is slow (costed, and a failure for
    `necessity`); twentytwo walks flat 10x5 at about 0.074."""
    fast = Course.parse("10x5@flat@rounds=200@seeds=2@minvel=0.05")
    slow = Course.parse("10x5@flat@rounds=200@seeds=2@minvel=0.2")
    assert (fast.minvel, slow.minvel) == (0.05, 0.2)
    ev = screen(load_rules("twentytwo"), [fast, slow], Weights())
    assert [r["slow"] for r in ev.screen] == [False, True]
    assert "@minvel=0.2" in ev.screen[1]["course"]
