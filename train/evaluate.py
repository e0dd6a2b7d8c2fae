"""Compare policies (checkpoints, rule files, rule-set names) on a set of tasks, benchmark protocol.

Every policy runs ``PolicyRunner(policy, shape, terrain, batch, seed).run(rounds)`` per task;
the table gives the mean velocity over the batch, the velocity as a ratio to the first
reference policy (``five`` by default) and how many worlds split. Example::

    .venv/bin/python train/evaluate.py baselines/learned/mppo-local-r1.zip five eight \\
        --tasks "10x5/flat;3x2/flat;20x10/flat;10x5/step:x=16,h=2" --json results.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")

try:
    from train import common
except ImportError:  # run as a script
    import common  # type: ignore[no-redef]

DEFAULT_TASKS = "10x5/flat;3x2/flat;20x10/flat;10x5/step:x=16,h=1;10x5/step:x=16,h=2;10x5/step:x=16,h=3"


def main(argv: list[str] | None = None) -> list[dict]:
    from ca_env.policies import make_policy

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "policies", nargs="+", help="checkpoint .zip, rule file or rule-set name; the first is the reference"
    )
    parser.add_argument("--tasks", default=DEFAULT_TASKS, help="shape/terrain pairs separated by ';'")
    parser.add_argument("--batch", type=int, default=16, help="worlds per task")
    parser.add_argument("--seed", type=int, default=0, help="seed of the worlds")
    parser.add_argument("--rounds", type=int, default=1000, help="rounds per task")
    parser.add_argument("--json", default="", help="write the rows to this file")
    args = parser.parse_args(argv)
    tasks = []
    for part in (p for p in args.tasks.split(";") if p.strip()):
        if "/" not in part:
            parser.error(f"task {part!r} must read shape/terrain")
        tasks.append(tuple(part.strip().split("/", 1)))
    policies = {spec: make_policy(spec) for spec in args.policies}
    rows = []
    for shape, terrain in tasks:
        reference = None
        for spec, policy in policies.items():
            res = common.evaluate(policy, shape, terrain, args.batch, args.seed, args.rounds)
            reference = res["velocity_mean"] if reference is None else reference
            ratio = res["velocity_mean"] / reference if reference else float("nan")
            row = {"policy": spec, **res, "ratio_to_reference": ratio}
            rows.append(row)
            print(
                f"{shape:>6} {terrain:<16} {Path(spec).name:<28} velocity {res['velocity_mean']:.4f} "
                f"(min {res['velocity_min']:.4f})  ratio {ratio:5.2f}  split {res['split_worlds']}/{args.batch}  "
                f"deadlocked {res['deadlocked_worlds']}/{args.batch}",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
