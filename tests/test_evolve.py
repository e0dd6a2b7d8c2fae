"""train/evolve.py: the lookup-table search scores rule files in the compiled kernel."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ca_env.core.local import local_safety_table, neighbourhood_space  # noqa: E402
from ca_env.core.simulator import Simulator  # noqa: E402
from ca_env.policies.rulesets import RulePolicy  # noqa: E402
from ca_env.policies.table import LookupTablePolicy, legal_masks_of  # noqa: E402
from ca_env.rulelang import load_rules  # noqa: E402
from train import evolve  # noqa: E402


def test_allowed_moves_are_legal_and_safe():
    allowed = evolve.allowed_moves(True)
    legal = legal_masks_of(neighbourhood_space()) & local_safety_table()
    for k in range(0, 3**8, 97):
        assert 0 in allowed[k]
        assert all((legal[k] >> m) & 1 for m in allowed[k] if m)


def test_window_codes_match_the_table_order():
    sim = Simulator(load_rules("five"), shape="4x3", batch=2, seed=0)
    sim.run(5)
    codes = evolve.window_codes(sim.world)
    from ca_env.core.local import neighbourhoods

    b = np.repeat(np.arange(2), 12)
    i = np.tile(np.arange(12), 2)
    windows = neighbourhoods(sim.world, b, i, 1)
    space = neighbourhood_space()
    assert np.array_equal(np.minimum(space[codes], 2), np.minimum(windows, 2))


def test_short_search_writes_a_checked_rule_file(tmp_path):
    out = tmp_path / "evolved.rules"
    cfg = evolve.Config(shapes="3x2,4x3", rounds=60, worlds=1, mu=2, lam=3, generations=2, out=str(out))
    report = evolve.main(cfg)
    assert report["evaluations"] >= 2 + 3 * 2
    rules = load_rules(str(out))  # parsed and physics-checked by the loader
    sim = Simulator(rules, shape="4x3", batch=2, seed=3)
    sim.run(100)
    assert all(s.splits == 0 for s in sim.summaries())  # shielded tables never split
    assert json.loads(out.with_suffix(".json").read_text())["best_min_ratio"] == report["best_min_ratio"]
    back = LookupTablePolicy.from_policy(RulePolicy(rules))  # the file holds a moving controller
    assert (back.moves != 0).sum() > 0


def test_board_fitness_is_the_board_cell_score(tmp_path):
    """--tasks scores a candidate with the board's own evaluate + run score (suite v2's law), on
    seeds it names."""
    from ca_env.bench.protocol import evaluate
    from ca_env.bench.scoring import run_score
    from ca_env.bench.suite import get_suite

    cfg = evolve.Config(tasks="flat-3x2,bumps-h1", task_seeds="100", looks=2, out=str(tmp_path / "b.rules"))
    fitness = evolve.BoardFitness(cfg)
    allowed = evolve.allowed_moves(True)
    moves = evolve.crop_table(evolve.EIGHT_3X3, allowed)
    worst, mean, per_task, visited = fitness(moves)
    policy = RulePolicy(evolve.rules_of(moves, "candidate")[1])
    tasks = {t.name: t for t in get_suite("v2").tasks}
    want = {
        n: run_score(evaluate(policy, tasks[n], 100).metrics.as_dict(), tasks[n])
        for n in ("flat-3x2", "bumps-h1")
    }
    assert per_task == want
    assert worst == min(want.values()) and mean == np.mean(list(want.values()))
    assert len(visited) > 0 and all(0 <= c < 3**8 for c in visited)


def test_board_fitness_tunes_on_the_train_split_only(tmp_path):
    """Suite v2's test split is held out: --tasks may not name it unless told to."""
    from ca_env.bench.suite import get_suite

    with pytest.raises(ValueError, match="test split"):
        evolve.BoardFitness(evolve.Config(tasks="flat-8x4", out=str(tmp_path / "x.rules")))
    fitness = evolve.BoardFitness(evolve.Config(tasks="train", out=str(tmp_path / "x.rules")))
    assert [t.name for t in fitness.tasks] == [t.name for t in get_suite("v2").split("train")]
    allowed = evolve.BoardFitness(
        evolve.Config(tasks="flat-8x4", allow_test_tasks=True, out=str(tmp_path / "x.rules"))
    )
    assert [t.name for t in allowed.tasks] == ["flat-8x4"]


def test_search_on_board_tasks_with_the_eight_crop(tmp_path):
    out = tmp_path / "board.rules"
    cfg = evolve.Config(tasks="flat-3x2", task_seeds="100", mu=2, lam=2, generations=1, init="", init_random=1,
                        init_eight=True, looks=2, out=str(out))  # fmt: skip
    report = evolve.main(cfg)
    assert report["evaluations"] == 3 + 2  # five crop, eight crop, one random; two offspring
    assert report["best_ratios"]["flat-3x2"] == report["best_mean_ratio"]
    load_rules(str(out))


# ---------------------------------------------------------------- --states 2 (two-state tables)


def _two_state(tmp_path, **kw):
    cfg = evolve.Config(states=2, tasks="flat-3x2", task_seeds="100", out=str(tmp_path / "two.rules"), **kw)
    fitness = evolve.BoardFitness(cfg)
    return cfg, fitness, evolve.TwoState(cfg, fitness.tasks, np.random.default_rng(0))


def test_two_state_window_codes_match_the_neighbourhoods():
    from ca_env.core.local import neighbourhoods

    sim = Simulator(load_rules("twentytwo"), shape="4x3", batch=2, seed=0)
    sim.run(7)
    codes = evolve.window_codes(sim.world, 2)
    windows = neighbourhoods(sim.world, np.repeat(np.arange(2), 12), np.tile(np.arange(12), 2), 1)
    assert np.array_equal(neighbourhood_space(2)[codes], windows)
    assert (codes >= 4**8).any()  # some module is active: its own state is in the code


def test_the_shield_keeps_every_two_state_candidate_split_free(tmp_path):
    """Random two-state tables and their mutants, shielded, never split; unshielded ones do."""
    rules = load_rules("twentytwo")
    seen = []
    for shape in ("4x3", "6x3"):
        sim = Simulator(rules, shape=shape, batch=2, seed=1)
        for _ in range(12):
            seen.append(evolve.window_codes(sim.world, 2))
            sim.run(5)
    codes = np.unique(np.concatenate(seen))
    splits = {}
    for shield in (True, False):
        _, _, two = _two_state(tmp_path, shield=shield)
        tables = [two.random(codes, size=len(codes)) for _ in range(4)]
        tables += [two.mutate(t, codes) for t in tables for _ in range(2)]
        count = 0
        for table in tables:
            built = evolve.rules_of(table, "candidate")
            assert built is not None and built[1].num_states == 2
            for shape in ("4x3", "6x3"):
                sim = Simulator(built[1], shape=shape, batch=3, seed=2)
                sim.run(80)
                count += sum(s.splits for s in sim.summaries())
        splits[shield] = count
    assert splits[True] == 0
    assert splits[False] > 0  # the test can fail: without the shield random tables split


def test_a_two_state_seed_plays_as_its_rule_set_on_the_board(tmp_path):
    """twentytwo, tabulated and shielded, scores what the board gives twentytwo on that cell."""
    from ca_env.bench.protocol import evaluate
    from ca_env.bench.scoring import run_score

    _, fitness, two = _two_state(tmp_path)
    table = two.seed(load_rules("twentytwo"))
    assert 0 < len(table.entries) < 2 * 4**8
    _, mean, per_task, visited = fitness(table)
    task = fitness.tasks[0]
    want = run_score(evaluate(RulePolicy(load_rules("twentytwo")), task, 100).metrics.as_dict(), task)
    assert per_task == {"flat-3x2": want}
    assert len(visited) and visited.max() < 2 * 4**8


def test_two_state_search_runs_end_to_end(tmp_path):
    out = tmp_path / "two.rules"
    cfg = evolve.Config(states=2, tasks="flat-3x2", task_seeds="100", init="rules/twentytwo.rules", mu=2, lam=2,
                        generations=2, init_random=1, looks=2, out=str(out))  # fmt: skip
    report = evolve.main(cfg)
    assert report["evaluations"] == 3 + 2 * 2  # five crop, twentytwo, one random; two offspring twice
    assert [row["seed"] for row in report["initial_population"]] == ["five-3x3", "twentytwo", "random"]
    rules = load_rules(str(out))  # parsed and physics-checked by the loader
    assert rules.num_states == 2 and rules.states == ("inactive", "active")
    assert report["best_mean_ratio"] >= max(row["best_mean"] for row in report["initial_population"])
    sim = Simulator(rules, shape="4x3", batch=2, seed=3)
    sim.run(100)
    assert all(s.splits == 0 for s in sim.summaries())


def test_two_states_need_the_board_fitness(tmp_path):
    import pytest

    with pytest.raises(ValueError, match="needs --tasks"):
        evolve.main(evolve.Config(states=2, generations=1, out=str(tmp_path / "x.rules")))
    with pytest.raises(ValueError, match="1 or 2"):
        evolve.main(evolve.Config(states=3, tasks="flat-3x2", generations=1, out=str(tmp_path / "x.rules")))
