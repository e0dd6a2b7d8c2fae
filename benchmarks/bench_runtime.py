"""The message runtime's tables: asynchrony (rule set x size x runtime), faults, meta-modules.

    OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_runtime.py \\
        --runs 1000 --out benchmarks/results/runtime.jsonl

Every run of the message runtime is one seed of ``run_messages`` (seeds 0..runs-1); the core
rows are the batched Simulator over the same number of worlds and rounds. ``--budget`` (seconds)
stops starting new runs of a row when its share of the time is spent, and the table prints the
number of runs actually made: never more than were run.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import time
from pathlib import Path

from tqdm.auto import tqdm

from ca_env.runtime.runner import RunConfig, run_messages

SIZES = {"10x5": 30, "20x10": 15}  # shape -> rounds per run


def core_row(rules: str, shape: str, rounds: int, runs: int, scheduler: str) -> dict:
    from ca_env.core.simulator import Simulator
    from ca_env.rulelang import load_rules

    sim = Simulator(load_rules(rules), shape=shape, batch=runs, scheduler=scheduler, seed=0)
    sim.run(rounds)
    s = sim.summaries()
    return {
        "rules": rules,
        "shape": shape,
        "runtime": f"core {scheduler}",
        "runs": runs,
        "rounds": rounds,
        "splits": sum(1 for r in s if r.splits),
        "velocity": statistics.mean(r.velocity for r in s),
        "messages_per_move": None,
        "lock_waits_per_move": None,
    }


def message_row(label: str, base: RunConfig, runs: int, budget: float, sink, pool=None) -> dict:
    """``runs`` seeds of ``base`` (in worker processes when ``pool`` is given), or as many as
    fit in ``budget`` seconds."""
    t0 = time.time()
    results = []
    configs = (RunConfig(**{**base.__dict__, "seed": seed}) for seed in range(runs))
    done = pool.imap(run_messages, configs, chunksize=4) if pool else map(run_messages, configs)
    with tqdm(total=runs, desc=label, leave=False, disable=None) as bar:
        for r in done:
            results.append(r)
            bar.update()
            if sink:
                sink.write(json.dumps({"row": label, **r}) + "\n")
                sink.flush()
            if time.time() - t0 > budget:
                break
    n = len(results)
    return {
        "rules": base.rules,
        "shape": base.shape,
        "runtime": label,
        "runs": n,
        "rounds": base.rounds,
        "splits": sum(1 for r in results if r["splits"]),
        "velocity": statistics.mean(r["velocity"] for r in results),
        "messages_per_move": statistics.mean(r["messages_per_move"] for r in results),
        "lock_waits_per_move": statistics.mean(r["lock_waits_per_move"] for r in results),
        "max_components": max(r["components"] for r in results),
        "incomplete": sum(1 for r in results if not r["completed"]),
        "stalled": sum(1 for r in results if r["stalled_rounds"] >= 10),
        "rejected": sum(r["rejected_moves"] for r in results),
        "lost": sum(r["lost_messages"] for r in results),
        "physical_modules": results[0]["physical_modules"],
        "sub_moves_per_move": statistics.mean(r["module_sub_moves"] / max(1, r["moves"]) for r in results),
        "seconds": round(time.time() - t0, 1),
    }


def fmt(v) -> str:
    if v is None:
        return "-"
    return f"{v:.4f}" if isinstance(v, float) and v < 10 else (f"{v:.0f}" if isinstance(v, float) else str(v))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs per row (seeds 0..runs-1)")
    ap.add_argument("--budget", type=float, default=float("inf"), help="seconds per message-runtime row")
    ap.add_argument("--rules", default="five,eight,twentytwo")
    ap.add_argument("--sizes", default="10x5,20x10")
    ap.add_argument("--parts", default="async,faults,meta,flood")
    ap.add_argument("--flood-runs", type=int, default=200, help="runs of each flood-check row")
    ap.add_argument("--out", help="append every run's JSON here")
    ap.add_argument("--workers", type=int, default=1, help="processes for the message-runtime runs")
    args = ap.parse_args()
    sink = open(args.out, "a") if args.out else None  # noqa: SIM115
    pool = multiprocessing.get_context("spawn").Pool(args.workers) if args.workers > 1 else None

    def row(label: str, cfg: RunConfig) -> dict:
        return message_row(label, cfg, args.runs, args.budget, sink, pool)

    rows = []
    parts = args.parts.split(",")
    for shape in args.sizes.split(","):
        rounds = SIZES[shape]
        for rules in args.rules.split(","):
            if "async" in parts:
                for sched in ("round-robin", "async"):
                    rows.append(core_row(rules, shape, rounds, args.runs, sched))
                base = RunConfig(rules=rules, shape=shape, rounds=rounds)
                rows.append(row("messages sync", base))
                if shape == "10x5":
                    nosync = RunConfig(rules=rules, shape=shape, rounds=rounds, sync=False)
                    rows.append(row("messages no-sync", nosync))
            print_rows(rows[-4:])
    if "faults" in parts:
        for label, cfg in (
            ("crash 1", RunConfig(shape="10x5", rounds=40, crash=1)),
            ("crash 3", RunConfig(shape="10x5", rounds=40, crash=3)),
            ("loss 1%", RunConfig(shape="10x5", rounds=40, loss=0.01)),
            ("loss 5%", RunConfig(shape="10x5", rounds=40, loss=0.05)),
        ):
            rows.append(row(f"messages sync, {label}", cfg))
            print_rows(rows[-1:])
    if "flood" in parts:  # the collapsed sense flood against the hop-by-hop one, same seeds
        for flood in ("collapsed", "hops"):
            cfg = RunConfig(shape="10x5", rounds=30, flood=flood)
            rows.append(
                message_row(f"messages sync, flood {flood}", cfg, args.flood_runs, args.budget, sink, pool)
            )
            print_rows(rows[-1:])
    if "meta" in parts:
        for shape in ("10x5",):
            cfg = RunConfig(shape=shape, rounds=30, meta=True)
            rows.append(row("messages sync, 2x2 meta-modules", cfg))
            print_rows(rows[-1:])
    print("\n## all rows")
    print_rows(rows)


def print_rows(rows: list[dict]) -> None:
    cols = ["rules", "shape", "runtime", "runs", "rounds", "splits", "velocity", "messages_per_move"]
    cols += [
        "lock_waits_per_move",
        "max_components",
        "incomplete",
        "stalled",
        "rejected",
        "lost",
        "physical_modules",
    ]
    cols += ["sub_moves_per_move", "seconds"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |", flush=True)


if __name__ == "__main__":
    Path("benchmarks/results").mkdir(exist_ok=True)
    main()
