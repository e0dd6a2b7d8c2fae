"""Speed of the simulator core: module-updates per second for the 5-rule set.

Prints, in one run, the compiled core at batch 1 and 256 on 10x5 and 40x20 robots, the
pure-Python reference simulator of the tests on the same robots, and the cost-per-round
scaling (4x the modules should cost at most 4.5x the time). Timings are wall-clock on
whatever else the machine is doing: compare figures from one run only.

    python benchmarks/bench_core.py [--seconds 2] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")  # before numba starts its OpenMP team

import numba  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from ca_env.core.simulator import Simulator  # noqa: E402
from ca_env.rulelang import load_rules


def time_core(shape: str, batch: int, seconds: float, connectivity: bool = True) -> tuple[float, float]:
    """(module-updates per second, microseconds per round per world)."""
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
    return n * batch * rounds / elapsed, elapsed / rounds / batch * 1e6


def time_reference(shape: str, seconds: float) -> float:
    from reference_sim import ReferenceSim

    ref = ReferenceSim("five", shape=shape, seed=0)
    rounds = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        ref.run(1)
        rounds += 1
    return ref.n * rounds / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="minimum timed seconds per figure")
    parser.add_argument("--threads", type=int, default=None, help="numba threads (default: all cores)")
    args = parser.parse_args()
    if args.threads:
        numba.set_num_threads(args.threads)
    print(
        f"# ca_env core benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"numba {numba.__version__}, {numba.get_num_threads()} threads"
    )
    print(f"{'simulator':<22}{'robot':>8}{'batch':>7}{'Mupdates/s':>12}{'us/round/world':>16}")
    figures = {}
    for shape in ("10x5", "40x20"):
        for batch in (1, 256):
            rate, per_round = time_core(shape, batch, args.seconds)
            figures[shape, batch] = per_round
            print(f"{'compiled core':<22}{shape:>8}{batch:>7}{rate / 1e6:>12.1f}{per_round:>16.2f}")
        rate = time_reference(shape, args.seconds)
        print(f"{'reference (Python)':<22}{shape:>8}{1:>7}{rate / 1e6:>12.3f}{'':>16}")
    rate, _ = time_core("10x5", 256, args.seconds, connectivity=False)
    print(f"{'core, no conn. check':<22}{'10x5':>8}{256:>7}{rate / 1e6:>12.1f}")
    print("\n# cost per round vs modules (batch 1, connectivity checked every round)")
    base = None
    for shape in ("10x5", "20x10", "40x20", "80x40"):
        _, per_round = time_core(shape, 1, args.seconds / 2)
        w, h = (int(v) for v in shape.split("x"))
        n = w * h
        base = base or (n, per_round)
        print(
            f"{shape:>8} {n:>6} modules {per_round:>10.2f} us/round  "
            f"x{per_round / base[1]:.2f} time for x{n / base[0]:.0f} modules"
        )


if __name__ == "__main__":
    main()
