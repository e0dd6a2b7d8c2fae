"""``benchmarks/limit.c``, the C reference of the random round-robin, plays exactly what the
simulator plays: the same final positions and states from one seed, for any compiled rule table
(the shipped sets, a two-state table, layers), so ``bench_core.py`` compares like with like."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import c_reference  # noqa: E402

CASES = [
    ("five", "10x5", 300, 3),
    ("eight", "6x3", 300, 1),
    ("twentytwo", "6x4", 200, 5),
    ("five", "4x2x2", 200, 7),  # two layers, each running the rules by itself
    ("baselines/learned/evolved-twostate-s1.rules", "5x3", 300, 2),  # two states, set_state
]


@pytest.fixture(scope="module")
def exe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not (shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")):
        pytest.skip("no C compiler")
    built = c_reference.build(tmp_path_factory.mktemp("limit"))
    assert built is not None
    return built


@pytest.mark.parametrize("plan", [True, False], ids=["plan", "plain"])
@pytest.mark.parametrize("rules, shape, rounds, seed", CASES)
def test_the_c_reference_ends_where_the_simulator_does(
    exe: Path, tmp_path: Path, rules: str, shape: str, rounds: int, seed: int, plan: bool
) -> None:
    rule_set = load_rules(str(REPO / rules) if rules.endswith(".rules") else rules)
    table = tmp_path / "table.txt"
    table.write_text(c_reference.export_tables(rule_set, plan=plan), encoding="utf-8")
    got = c_reference.run(exe, table, shape, rounds, seed, positions=tmp_path / "pos.txt")
    sim = Simulator(rule_set, shape=shape, seed=seed)
    sim.run(rounds)
    assert got.positions is not None and got.states is not None
    assert np.array_equal(got.positions, sim.world.pos[0]), (rules, shape)
    assert np.array_equal(got.states, sim.world.state[0])
    assert got.moves == sim.summary().moves > 0
    assert got.velocity == pytest.approx(sim.summary().velocity, abs=1e-6)
