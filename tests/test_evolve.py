"""train/evolve.py: the lookup-table search scores rule files in the compiled kernel."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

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
    """--tasks scores a candidate with the board's own evaluate + cell score, on seeds it names."""
    from ca_env.bench.protocol import evaluate
    from ca_env.bench.scoring import score_metrics
    from ca_env.bench.suite import get_suite

    cfg = evolve.Config(tasks="flat-3x2,bumps-h1", task_seeds="100", looks=2, out=str(tmp_path / "b.rules"))
    fitness = evolve.BoardFitness(cfg)
    allowed = evolve.allowed_moves(True)
    moves = evolve.crop_table(evolve.EIGHT_3X3, allowed)
    worst, mean, per_task, visited = fitness(moves)
    policy = RulePolicy(evolve.rules_of(moves, "candidate")[1])
    tasks = {t.name: t for t in get_suite("v1").tasks}
    want = {n: score_metrics(evaluate(policy, tasks[n], 100).metrics, tasks[n].v_ref, tasks[n].pass_x is not None)
            for n in ("flat-3x2", "bumps-h1")}  # fmt: skip
    assert per_task == want
    assert worst == min(want.values()) and mean == np.mean(list(want.values()))
    assert len(visited) > 0 and all(0 <= c < 3**8 for c in visited)


def test_search_on_board_tasks_with_the_eight_crop(tmp_path):
    out = tmp_path / "board.rules"
    cfg = evolve.Config(tasks="flat-3x2", task_seeds="100", mu=2, lam=2, generations=1, init="", init_random=1,
                        init_eight=True, looks=2, out=str(out))  # fmt: skip
    report = evolve.main(cfg)
    assert report["evaluations"] == 3 + 2  # five crop, eight crop, one random; two offspring
    assert report["best_ratios"]["flat-3x2"] == report["best_mean_ratio"]
    load_rules(str(out))
