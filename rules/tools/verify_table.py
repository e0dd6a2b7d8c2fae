"""Regenerate the verification table of rules/README.md: one ``ca-env verify`` per row, printed
as a markdown row with the command that reproduces it.

    .venv/bin/python rules/tools/verify_table.py [--only five,eight] > /tmp/verification.md

Round-robin rows use the partial-order reduction (``--no-reduction`` gives the full graph's
counts). "violated (k steps)" gives the length of the shortest counterexample; "(inexact edges)" marks an
async row whose search needed over-approximated steps (docs/verification.md). Timings are of
this machine and this run; states, transitions and verdicts do not depend on it.
"""

from __future__ import annotations

import argparse

from ca_env.verify import verify

#: (rules, shape, terrain, scheduler, max_states or None for the default bound)
CASES: tuple[tuple[str, str, str, str, int | None], ...] = (
    *(
        ("five", s, "flat", "round-robin", None)
        for s in ("3x2", "4x2", "5x2", "3x3", "4x3", "5x3", "3x4", "6x3", "5x4", "6x4")
    ),
    *(("five", s, "flat", "async", None) for s in ("3x2", "4x2", "3x3", "4x3", "5x3")),
    ("eight", "3x2", "flat", "round-robin", None),
    ("eight", "3x2", "step:x=4,h=1", "round-robin", None),
    ("eight", "3x2", "step:x=4,h=2", "round-robin", None),
    ("eight", "3x2", "wall:x=4,h=1,w=1", "round-robin", None),
    ("eight", "3x2", "wall:x=4,h=2,w=1", "round-robin", None),
    ("eight", "3x2", "bumps:x=4,h=1,w=1,gap=2,n=2", "round-robin", None),
    ("eight", "3x2", "pits:x=4,d=1,w=2,gap=6,n=1", "round-robin", None),
    ("eight_rulesmd", "3x2", "pits:x=4,d=1,w=2,gap=6,n=1", "round-robin", None),
    ("eight", "3x2", "step:x=4,h=1", "async", None),
    ("eight", "4x3", "step:x=5,h=2", "round-robin", None),
    ("eight", "4x3", "step:x=5,h=3", "round-robin", None),
    *(("twentytwo", s, "flat", "round-robin", None) for s in ("3x2", "4x2", "3x3", "4x3")),
    *(("twentytwo", s, "flat", "async", None) for s in ("3x2", "4x2", "3x3", "4x3")),
    ("twentytwo", "3x2", "step:x=4,h=2", "round-robin", None),
    ("twentytwo", "3x2", "step:x=4,h=2", "async", None),
    ("twentytwo", "3x2", "wall:x=4,h=2,w=1", "round-robin", None),
    ("twentytwo", "3x2", "wall:x=4,h=2,w=1", "async", None),
    ("twentytwo", "3x2", "wall:x=4,h=3,w=1", "round-robin", None),
    ("twentytwo", "3x2", "wall:x=4,h=3,w=1", "async", None),
    ("twentytwo", "3x3", "wall:x=4,h=4,w=1", "round-robin", None),
    ("five", "3x2", "pits:x=4,d=1,w=6,gap=6,n=1", "round-robin", None),
)

HEADER = (
    "| rules | shape | terrain | scheduler | states | transitions | safety | deadlock-free | progress "
    "| grounded | livelock-free | s | states/s | bytes/state | command |\n"
    "|---|---|---|---|---:|---:|---|---|---|---|---|---:|---:|---:|---|"
)


def row(rules: str, shape: str, terrain: str, scheduler: str, max_states: int | None) -> str:
    result = verify(rules, shape, terrain, scheduler, max_states)

    def verdict(key: str) -> str:
        value = result.verdicts[key]
        if value == "violated" and key in result.traces:
            return f"**violated** ({len(result.traces[key].steps)} steps)"
        return value

    sched = scheduler if result.exact else f"{scheduler} (inexact edges)"
    bound = f" --max-states {max_states}" if max_states else ""
    command = (
        f"ca-env verify --rules {rules} --shape {shape} --terrain {terrain} --scheduler {scheduler}{bound}"
    )
    return (
        f"| {rules} | {shape} | {terrain} | {sched} | {result.states} | {result.transitions} "
        f"| {verdict('safety')} | {verdict('deadlock_free')} | {verdict('progress')} "
        f"| {verdict('grounded')} | {verdict('livelock_free')} | {result.seconds:.2f} "
        f"| {result.states_per_second:.0f} | {result.bytes_per_state:.0f} | `{command}` |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=None, help="comma-separated rule-set names to keep")
    args = parser.parse_args()
    keep = None if args.only is None else set(args.only.split(","))
    verify("five", "3x2")  # load the compiled search before the first timed row
    print(HEADER)
    for case in CASES:
        if keep is None or case[0] in keep:
            print(row(*case), flush=True)


if __name__ == "__main__":
    main()
