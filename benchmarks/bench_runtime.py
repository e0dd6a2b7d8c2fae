"""The message runtime's tables: asynchrony (rule set x size x runtime), faults, meta-modules.

    OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_runtime.py \\
        --runs 1000 --workers 2 --out runtime.jsonl
    .venv/bin/python benchmarks/bench_runtime.py --summarize benchmarks/results/runtime.jsonl.gz

Every run of the message runtime is one seed of ``run_messages`` (seeds 0..runs-1); the core
rows are the batched Simulator over the same number of worlds and rounds. ``--budget`` (seconds)
stops starting new runs of a row when its share of the time is spent, and the table prints the
number of runs actually made: never more than were run.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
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
        "splits_95": wilson_upper(sum(1 for r in s if r.splits), runs),
        "velocity": interval([r.velocity for r in s]),
        "messages_per_move": None,
        "lock_waits_per_move": None,
    }


def message_row(
    label: str, base: RunConfig, runs: int, budget: float, sink, pool=None, first_seed: int = 0
) -> dict:
    """``runs`` seeds of ``base`` from ``first_seed`` on (in worker processes when ``pool`` is
    given), or as many as fit in ``budget`` seconds."""
    t0 = time.time()
    results = []
    seeds = range(first_seed, first_seed + runs)
    configs = (RunConfig(**{**base.__dict__, "seed": seed}) for seed in seeds)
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
    return summarize(label, base.rounds, results, time.time() - t0)


def summarize(label: str, rounds: int, results: list[dict], seconds: float | None = None) -> dict:
    """One table row of a message-runtime row's runs: counts, and means with 95% intervals."""
    n = len(results)
    split_runs = sum(1 for r in results if r["splits"])
    return {
        "rules": results[0]["rules"],
        "shape": results[0]["shape"],
        "runtime": label,
        "runs": n,
        "rounds": rounds,
        "splits": split_runs,
        "splits_95": wilson_upper(split_runs, n),
        "velocity": interval([r["velocity"] for r in results]),
        "messages_per_move": statistics.mean(r["messages_per_move"] for r in results),
        "lock_waits_per_move": statistics.mean(r["lock_waits_per_move"] for r in results),
        "max_components": max(r["components"] for r in results),
        "cut_by_crash": sum(1 for r in results if r.get("cut_by_crash")),
        "held_by_dead": sum(1 for r in results if r.get("splits_held_by_dead")),
        "incomplete": sum(1 for r in results if not r["completed"]),
        "stalled": sum(1 for r in results if r.get("stalled", r["stalled_rounds"] >= 10)),
        "stuck_turns": sum(r.get("stuck_turns", 0) for r in results),
        "dead_on_top": sum(1 for r in results if r.get("crashed_on_top")),
        "stalled_dead_on_top": sum(
            1 for r in results if r.get("crashed_on_top") and r.get("stalled", r["stalled_rounds"] >= 10)
        ),
        "rejected": sum(r["rejected_moves"] for r in results),
        "lost": sum(r["lost_messages"] for r in results),
        "physical_modules": results[0]["physical_modules"],
        "sub_moves_per_move": statistics.mean(r["module_sub_moves"] / max(1, r["moves"]) for r in results),
        "seconds": None if seconds is None else round(seconds),
    }


def interval(values: list[float]) -> str:
    """Mean and its 95% interval (normal approximation over runs)."""
    m = statistics.mean(values)
    half = 1.96 * statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
    return f"{m:.4f} [{m - half:.4f}, {m + half:.4f}]"


def wilson_upper(k: int, n: int, z: float = 1.96) -> str:
    """Upper end of the 95% Wilson interval of a rate k/n, as a percentage (0 of 1000: 0.38%)."""
    p = k / n
    centre = p + z * z / (2 * n)
    spread = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return f"{100 * (centre + spread) / (1 + z * z / n):.2f}%"


def summarize_file(path: str) -> list[dict]:
    """The rows of a ``--out`` file (every run's JSON), in the order they first appear."""
    groups: dict[tuple, list[dict]] = {}
    with gzip.open(path, "rt") if path.endswith(".gz") else open(path) as f:
        for line in f:
            r = json.loads(line)
            groups.setdefault((r["row"], r["rules"], r["shape"]), []).append(r)
    return [summarize(label, round(rs[0]["rounds"]), rs) for (label, _, _), rs in groups.items()]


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
    ap.add_argument(
        "--parts",
        default="async,loss,faults,meta,flood",
        help="async (rule set x size x runtime, --runs a row), loss (1%% and 5%% message loss, --runs "
        "a row), faults (crashes, --fault-runs a row), meta, flood",
    )
    ap.add_argument("--flood-runs", type=int, default=200, help="runs of each flood-check row")
    ap.add_argument("--out", help="append every run's JSON here")
    ap.add_argument("--workers", type=int, default=1, help="processes for the message-runtime runs")
    ap.add_argument("--variants", default="sync,no-sync", help="message-runtime rows of the async part")
    ap.add_argument("--fault-runs", type=int, default=300, help="runs of each fault and meta-module row")
    ap.add_argument(
        "--first-seed", type=int, default=0, help="message-runtime rows run seeds first..first+runs-1"
    )
    ap.add_argument("--gap-runs", type=int, default=16, help="seeds of the no-sync study (--parts gap)")
    ap.add_argument("--losses", default="0.01,0.05", help="message-loss rates of the loss part")
    ap.add_argument("--fault-rules", default="five,eight,twentytwo", help="rule sets of the crash rows")
    ap.add_argument("--dead-as", default="module,obstacle", help="what the dead are, in the crash rows")
    ap.add_argument("--summarize", metavar="JSONL", help="only print the table of an --out file (.gz too)")
    args = ap.parse_args()
    if args.summarize:
        print_rows(summarize_file(args.summarize))
        return
    sink = open(args.out, "a") if args.out else None  # noqa: SIM115
    pool = multiprocessing.get_context("spawn").Pool(args.workers) if args.workers > 1 else None

    def row(label: str, cfg: RunConfig, runs: int = args.runs) -> dict:
        return message_row(label, cfg, runs, args.budget, sink, pool, args.first_seed)

    rows = []
    parts = args.parts.split(",")
    for shape in args.sizes.split(","):
        rounds = SIZES[shape]
        for rules in args.rules.split(","):
            if "async" in parts:
                for sched in ("round-robin", "async"):
                    rows.append(core_row(rules, shape, rounds, args.runs, sched))
                base = RunConfig(rules=rules, shape=shape, rounds=rounds)
                if "sync" in args.variants.split(","):
                    rows.append(row("messages sync", base))
                if shape == "10x5" and "no-sync" in args.variants.split(","):
                    nosync = RunConfig(rules=rules, shape=shape, rounds=rounds, sync=False)
                    rows.append(row("messages no-sync", nosync))
                print_rows(rows[-4:])
    if "loss" in parts:
        for loss in (float(v) for v in args.losses.split(",")):
            cfg = RunConfig(shape="10x5", rounds=40, loss=loss)
            rows.append(row(f"messages sync, loss {loss:.0%}", cfg))
            print_rows(rows[-1:])
    if "faults" in parts:
        faults = [
            (f"crash 1, dead as {d}", RunConfig(rules=r, shape="10x5", rounds=40, crash=1, dead_as=d))
            for r in args.fault_rules.split(",")
            for d in args.dead_as.split(",")
        ]
        if "five" in args.fault_rules.split(",") and "module" in args.dead_as.split(","):
            faults.append(("crash 3, dead as module", RunConfig(shape="10x5", rounds=40, crash=3)))
        for label, cfg in faults:
            rows.append(row(f"messages sync, {label}", cfg, args.fault_runs))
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
            rows.append(row("messages sync, 2x2 meta-modules", cfg, args.fault_runs))
            print_rows(rows[-1:])
    if "gap" in parts:
        gap_table(args.gap_runs, pool)
    print("\n## all rows")
    print_rows(rows)


GAP_PHASES = ("time_idle", "time_sensing", "time_waiting", "time_locking", "time_acting")


def gap_table(runs: int, pool=None) -> None:
    """Where the time goes with and without the synchronizer (five rules, 10x5, 30 rounds): per
    module turn, the virtual time in each phase; turns given up and why; moves per round and
    per unit of time; the spread of turn counts over modules at the end."""
    print(f"\n## the no-sync gap (five, 10x5, 30 rounds, seeds 0..{runs - 1})")
    cols = ["variant", "velocity / round", "velocity / time", "virtual time", "moves", "turns"]
    cols += ["do-nothing turns", "given-up tries", "intruders", "lock time-outs", "stale views"]
    cols += [p.replace("time_", "") + " / turn" for p in GAP_PHASES]
    cols += ["turns min-max"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for sync in (True, False):
        configs = [RunConfig(rules="five", shape="10x5", rounds=30, seed=s, sync=sync) for s in range(runs)]
        rs = list(pool.imap(run_messages, configs)) if pool else [run_messages(c) for c in configs]
        n = len(rs)

        def mean(key: str, rs: list[dict] = rs) -> float:
            return statistics.mean(r[key] for r in rs)

        turns = mean("rounds") * rs[0]["modules"]
        cells = ["sync" if sync else "no-sync", f"{mean('velocity'):.4f}", f"{mean('velocity_per_time'):.6f}"]
        cells += [f"{mean('virtual_time'):.0f}", f"{mean('moves'):.0f}", f"{turns:.0f}"]
        cells += [f"{mean(k):.0f}" for k in ("noop_turns", "aborted_turns", "intruders", "lock_timeouts")]
        cells += [f"{mean('stale_views'):.1f}"]
        cells += [f"{sum(r[p] for r in rs) / n / turns:.1f}" for p in GAP_PHASES]
        cells += [f"{mean('module_turns_min'):.0f}-{mean('module_turns_max'):.0f}"]
        print("| " + " | ".join(cells) + " |", flush=True)


def print_rows(rows: list[dict]) -> None:
    cols = ["rules", "shape", "runtime", "runs", "rounds", "splits", "splits_95", "velocity"]
    cols += ["messages_per_move", "lock_waits_per_move", "max_components", "cut_by_crash", "held_by_dead"]
    cols += ["incomplete", "stalled", "dead_on_top", "stalled_dead_on_top", "stuck_turns", "rejected", "lost"]
    cols += ["physical_modules"]
    cols += ["sub_moves_per_move", "seconds"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |", flush=True)


if __name__ == "__main__":
    Path("benchmarks/results").mkdir(exist_ok=True)
    main()
