"""The C reference of the random round-robin (``benchmarks/limit.c``): export a compiled rule
table for it, build it, run it.

``export_tables`` writes any :class:`ca_env.core.rules.RuleTables` (every ``forbid`` row, each
rule's move and new state, and its match plan) as the text ``limit.c`` reads, so the C program
plays the same rule set as the simulator, not a hand-copied one. ``tests/test_c_reference.py``
checks that both end with the same positions and states from one seed; ``bench_core.py`` times
the two against each other.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ca_env.core.geometry import DIRECTIONS
from ca_env.core.rules import PLAN_CATEGORIES, RuleTables, as_tables

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "limit.c"
MAGIC = "ca_env-rule-table-v1"


def export_tables(rules: object, plan: bool = True) -> str:
    """The text form of a rule set's compiled tables that ``limit.c`` reads (``plan=False``
    leaves the match plan out: the C program then matches every rule's ``forbid`` row, the
    simulator's plain matcher)."""
    t: RuleTables = as_tables(rules)  # type: ignore[arg-type]
    k, c = t.forbid.shape
    lines = [MAGIC, f"{k} {c} {t.radius_x} {t.radius_y} {t.num_states} {t.initial_state}"]
    for r in range(k):
        dx, dy = DIRECTIONS[int(t.moves[r])]
        lines.append(
            " ".join(f"{int(v):x}" for v in t.forbid[r]) + f" {int(dx)} {int(dy)} {int(t.set_states[r])}"
        )
    match_plan = t.plan
    usable = plan and match_plan.usable
    lines.append(f"{int(usable)} {len(match_plan.offsets) if usable else 0}")
    if usable:
        assert match_plan.kill.shape[1] == PLAN_CATEGORIES
        for (dx, dy), row in zip(match_plan.offsets, match_plan.kill, strict=True):
            lines.append(f"{int(dx)} {int(dy)} " + " ".join(f"{int(v):x}" for v in row))
    return "\n".join(lines) + "\n"


def build(workdir: Path) -> Path | None:
    """Compile ``limit.c`` into ``workdir``; None when no C compiler is on PATH."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None
    exe = workdir / "limit"
    subprocess.run([cc, "-O3", "-march=native", str(SOURCE), "-o", str(exe)], check=True, capture_output=True)
    return exe


@dataclass(frozen=True)
class CRun:
    updates_per_s: float  # module-updates per second
    velocity: float
    moves: int
    positions: np.ndarray | None  # (N, 3) int64 x, y, z in id order, when asked for
    states: np.ndarray | None  # (N,) int64


def run(exe: Path, table: Path, shape: str, rounds: int, seed: int, positions: Path | None = None) -> CRun:
    """Run the C reference on a W x H (x D) block for ``rounds`` rounds from ``seed``."""
    dims = [int(v) for v in shape.split("x")] + [1]
    w, h, d = dims[0], dims[1], dims[2]
    args = [str(exe), str(table), str(w), str(h), str(d), str(rounds), str(seed)]
    if positions is not None:
        args.append(str(positions))
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    m = re.search(r"([\d.]+)M module-updates/s, velocity ([-\d.]+), moves (\d+)", out)
    if m is None:
        raise RuntimeError(f"unexpected output of limit.c: {out!r}")
    pos = st = None
    if positions is not None:
        rows = np.loadtxt(positions, dtype=np.int64, ndmin=2)
        pos, st = rows[:, :3], rows[:, 3]
    return CRun(float(m[1]) * 1e6, float(m[2]), int(m[3]), pos, st)
