"""Speed of the simulator core: module-updates per second for the 5-rule set, against C.

Prints, in one run: the compiled core and ``benchmarks/limit.c`` (the project's C reference of
the random round-robin, one world, playing the 5-rule set's compiled table exported by
``benchmarks/c_reference.py``: the same permutation draws, the same match plan, the same final
positions, which ``tests/test_c_reference.py`` checks; built here with ``cc -O3 -march=native``
when a C compiler is found) back to back on the same core, ``--repeat`` times each, with the
median ratio per shape; the core at batch 256 on one thread and on two (the scaling); the pure-Python
reference simulator of the tests; and the cost-per-round scaling in modules. Timings are
wall-clock on whatever else the machine is doing (the load average is printed): compare
figures from one run only.

    python benchmarks/bench_core.py [--seconds 2] [--repeat 3] [--threads 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")  # before numba starts its OpenMP team

import numba  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[0] / "tests"))
sys.path.insert(0, str(HERE))

import c_reference  # noqa: E402

from ca_env.core.simulator import Simulator  # noqa: E402
from ca_env.rulelang import load_rules  # noqa: E402

SHAPES = ("10x5", "40x20")


def time_core(
    shape: str, batch: int, seconds: float, connectivity: bool = True
) -> tuple[float, float, float]:
    """(module-updates per second, microseconds per round per world, velocity of world 0)."""
    sim = Simulator(load_rules("five"), shape=shape, batch=batch, seed=0, check_connectivity=connectivity)
    sim.run(3)  # compile and warm up
    n = sim.world.modules
    rounds = 8
    while True:
        start = time.perf_counter()
        sim.run(rounds)
        elapsed = time.perf_counter() - start
        if elapsed > seconds:
            break
        rounds *= 2
    return n * batch * rounds / elapsed, elapsed / rounds / batch * 1e6, sim.summary(0).velocity


def build_c_loop(workdir: Path) -> tuple[Path, Path] | None:
    """Compile limit.c and export the 5-rule set's table for it; None when no C compiler is on PATH."""
    exe = c_reference.build(workdir)
    if exe is None:
        return None
    table = workdir / "five.table"
    table.write_text(c_reference.export_tables(load_rules("five")), encoding="utf-8")
    return exe, table


def time_c(built: tuple[Path, Path], shape: str, seconds: float) -> tuple[float, float]:
    """(module-updates per second, velocity) of the C reference, runs totalling about ``seconds``
    (each run from seed 0, as the core's; rounds doubling while the total is short)."""
    exe, table = built
    rounds, updates, busy, vel = 64, 0.0, 0.0, float("nan")
    n = 1
    for v in shape.split("x"):
        n *= int(v)
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        got = c_reference.run(exe, table, shape, rounds, 0)
        done = float(n * rounds)
        updates += done
        busy += done / got.updates_per_s
        vel = got.velocity
        rounds = min(rounds * 2, 1 << 16)
    return updates / busy, vel


def time_reference(shape: str, seconds: float) -> float:
    from reference_sim import ReferenceSim

    ref = ReferenceSim("five", shape=shape, seed=0)
    rounds = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        ref.run(1)
        rounds += 1
    return ref.n * rounds / (time.perf_counter() - start)


def _pin_one_core() -> set[int] | None:
    """Pin this process (and the C loop it starts) to one core; return the old affinity."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    old = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(old)})
    return old


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="minimum timed seconds per figure")
    parser.add_argument("--repeat", type=int, default=3, help="C/core pairs per shape (medians are reported)")
    parser.add_argument("--threads", type=int, default=2, help="numba threads for the scaling figure")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--quick", action="store_true", help="skip the reference and the module scaling")
    args = parser.parse_args()
    out: dict = {
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "numba": numba.__version__,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "load_average_start": os.getloadavg(),
    }
    say = (lambda *a, **k: None) if args.json else print
    say(
        f"# ca_env core benchmark: {out['machine']}, {out['cpu_count']} cores, numba {out['numba']}, "
        f"load average {tuple(round(x, 2) for x in out['load_average_start'])}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        exe = build_c_loop(Path(tmp))
        out["c_compiler"] = exe is not None
        # 1. one thread, one core: the core against the C loop, pairs back to back
        numba.set_num_threads(1)
        old_affinity = _pin_one_core()
        say("\n# one thread, pinned to one core: 5-rule set, batch 1, connectivity checked every round")
        say(
            f"{'robot':>7}{'run':>5}{'C Mupd/s':>11}{'core Mupd/s':>13}{'ratio':>7}{'C vel':>8}{'core vel':>9}"
        )
        out["vs_c"] = {}
        for shape in SHAPES:
            rows = []
            for rep in range(args.repeat):
                c_rate, c_vel = time_c(exe, shape, args.seconds) if exe else (float("nan"), float("nan"))
                core_rate, _, core_vel = time_core(shape, 1, args.seconds)
                rows.append((c_rate, core_rate))
                say(
                    f"{shape:>7}{rep + 1:>5}{c_rate / 1e6:>11.1f}{core_rate / 1e6:>13.1f}"
                    f"{core_rate / c_rate:>7.2f}{c_vel:>8.4f}{core_vel:>9.4f}"
                )
            ratios = [core / c for c, core in rows]
            entry = {
                "c_mupdates": [c / 1e6 for c, _ in rows],
                "core_mupdates": [core / 1e6 for _, core in rows],
                "ratio_median": statistics.median(ratios),
            }
            out["vs_c"][shape] = entry
            say(f"{shape:>7} median ratio core / C: {entry['ratio_median']:.2f}")
        nc_rate, _, _ = time_core("40x20", 1, args.seconds, connectivity=False)
        out["core_no_connectivity_40x20_mupdates"] = nc_rate / 1e6
        say(f"{'40x20':>7} core without the connectivity check: {nc_rate / 1e6:.1f}M")
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
    # 2. threads: batch 256, one thread then several, back to back (at most the thread team numba
    # was started with: NUMBA_NUM_THREADS=1, as `make test` sets it, leaves one)
    if args.threads > numba.config.NUMBA_NUM_THREADS:
        say(f"# --threads {args.threads} > NUMBA_NUM_THREADS={numba.config.NUMBA_NUM_THREADS}: using that")
        args.threads = numba.config.NUMBA_NUM_THREADS
    say(f"\n# batch 256: one thread against {args.threads} (all cores unpinned)")
    say(f"{'robot':>7}{'run':>5}{'1 thread':>10}{f'{args.threads} threads':>12}{'speed-up':>10}")
    out["threads"] = {}
    for shape in SHAPES:
        rows = []
        for rep in range(args.repeat):
            numba.set_num_threads(1)
            one, _, _ = time_core(shape, 256, args.seconds)
            numba.set_num_threads(args.threads)
            many, _, _ = time_core(shape, 256, args.seconds)
            rows.append((one, many))
            say(f"{shape:>7}{rep + 1:>5}{one / 1e6:>10.1f}{many / 1e6:>12.1f}{many / one:>10.2f}")
        entry = {
            "one_thread_mupdates": [a / 1e6 for a, _ in rows],
            "threads_mupdates": [b / 1e6 for _, b in rows],
            "speedup_median": statistics.median(b / a for a, b in rows),
        }
        c_med = statistics.median(out["vs_c"][shape]["c_mupdates"]) * 1e6
        entry["per_core_vs_c_median"] = statistics.median(b / args.threads / c_med for _, b in rows)
        out["threads"][shape] = entry
        say(
            f"{shape:>7} median speed-up {entry['speedup_median']:.2f}, per core against C "
            f"{entry['per_core_vs_c_median']:.2f}"
        )
    numba.set_num_threads(1)
    if not args.quick:
        say("\n# pure-Python reference simulator (tests/reference_sim.py), batch 1")
        out["reference_mupdates"] = {}
        for shape in SHAPES:
            rate = time_reference(shape, args.seconds)
            out["reference_mupdates"][shape] = rate / 1e6
            say(f"{shape:>7}{rate / 1e6:>10.3f}M")
        say("\n# cost per round vs modules (batch 1, one thread, connectivity checked every round)")
        base = None
        out["per_round_us"] = {}
        for shape in ("10x5", "20x10", "40x20", "80x40"):
            _, per_round, _ = time_core(shape, 1, args.seconds / 2)
            w, h = (int(v) for v in shape.split("x"))
            n = w * h
            base = base or (n, per_round)
            out["per_round_us"][shape] = per_round
            say(
                f"{shape:>8} {n:>6} modules {per_round:>10.2f} us/round  "
                f"x{per_round / base[1]:.2f} time for x{n / base[0]:.0f} modules"
            )
    out["load_average_end"] = os.getloadavg()
    say(
        f"\nload average at the end {tuple(round(x, 2) for x in out['load_average_end'])} (shared machine: noisy)"
    )
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
