"""Benchmark-cell time of a learned checkpoint against the same policy exported as rules.

For each task: the exported rule file on the compiled Simulator, one seed at a time (how the
benchmark runs rule files); the network through :func:`ca_env.bench.protocol.evaluate_seeds`
(all seeds of the cell in one PolicyRunner batch, as ``ca-env bench run`` plays it: decisions
remembered per neighbourhood, rounds compiled, the network asked only about windows never met);
and the network one seed at a time through :func:`~ca_env.bench.protocol.evaluate`. The rows of
all three must agree (checked). Wall-clock and CPU seconds, after a warm-up; shared machine:
noisy. Target (issue 14): batched at most ``TARGET`` times the rules' wall time.

    python benchmarks/bench_eval.py [--checkpoint baselines/learned/mppo-spaced-shield-r1.zip]
        [--tasks flat-10x5 bumps-h2 mixed] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")

from ca_env.bench.protocol import evaluate, evaluate_seeds  # noqa: E402
from ca_env.bench.suite import SUITES  # noqa: E402
from ca_env.policies import make_policy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: the batched path may take at most this many times the exported rules' time
TARGET = 3.0


def _timed(fn):  # noqa: ANN001, ANN202
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(ROOT / "baselines/learned/mppo-spaced-shield-r1.zip"))
    parser.add_argument("--tasks", nargs="+", default=["flat-10x5", "bumps-h2", "mixed"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    net = make_policy(args.checkpoint)
    rules = make_policy(str(Path(args.checkpoint).with_suffix(".rules")))
    suite = SUITES["v0"]
    warm = suite.task("flat-3x2")
    evaluate(rules, warm, 0), evaluate(net, warm, 0), evaluate_seeds(net, warm, warm.seeds)  # compile
    rows = {}
    for name in args.tasks:
        task = suite.task(name)
        by_rules, w_rules, c_rules = _timed(lambda task=task: [evaluate(rules, task, s) for s in task.seeds])
        batched, w_batch, c_batch = _timed(lambda task=task: evaluate_seeds(net, task, task.seeds))
        single, w_one, c_one = _timed(lambda task=task: [evaluate(net, task, s) for s in task.seeds])
        same = all(
            a.metrics == b.metrics == c.metrics for a, b, c in zip(by_rules, batched, single, strict=True)
        )
        rows[name] = {
            "seeds": len(task.seeds),
            "rules_s": [w_rules, c_rules],
            "network_batched_s": [w_batch, c_batch],
            "network_one_seed_at_a_time_s": [w_one, c_one],
            "batched_over_rules_wall": w_batch / w_rules,
            "batched_over_rules_cpu": c_batch / c_rules,
            "rows_identical": same,
        }
    worst = max(r["batched_over_rules_wall"] for r in rows.values())
    meta = {
        "load_average": os.getloadavg(),
        "checkpoint": Path(args.checkpoint).name,
        "target_ratio": TARGET,
        "worst_batched_over_rules_wall": worst,
        "target_met": worst <= TARGET and all(r["rows_identical"] for r in rows.values()),
    }
    if args.json:
        print(json.dumps({"tasks": rows, **meta}))
        return
    print(f"# {meta['checkpoint']}: seconds per cell (wall / cpu), all seeds of the cell")
    print(f"{'task':<12}{'rules':>14}{'net batched':>16}{'net 1 by 1':>16}{'batched/rules':>16}  rows")
    for name, r in rows.items():
        print(
            f"{name:<12}{r['rules_s'][0]:>7.2f}/{r['rules_s'][1]:<6.2f}{r['network_batched_s'][0]:>8.2f}/"
            f"{r['network_batched_s'][1]:<7.2f}{r['network_one_seed_at_a_time_s'][0]:>8.2f}/"
            f"{r['network_one_seed_at_a_time_s'][1]:<7.2f}{r['batched_over_rules_wall']:>8.1f}x/"
            f"{r['batched_over_rules_cpu']:.1f}x  {'identical' if r['rows_identical'] else 'DIFFER'}"
        )
    verdict = "met" if meta["target_met"] else "NOT met"
    print(f"target batched/rules <= {TARGET:.0f}x (wall, rows identical): {verdict} (worst {worst:.1f}x)")
    print(f"load average {tuple(round(x, 2) for x in meta['load_average'])} (shared machine: noisy)")


if __name__ == "__main__":
    main()
