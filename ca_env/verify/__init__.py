"""Exhaustive verification of a rule set on a small robot: every schedule, every reachable state.

``ca-env verify --rules five --shape 4x2 --scheduler round-robin`` explores every state reachable
from the start block (up to translation, see ``docs/verification.md``) and reports safety (one
piece), deadlock freedom and progress (no cycle that fails to move east) separately, each with
the shortest counterexample when it fails, and two more: grounded (some module touches the
terrain in every state) and livelock freedom (no cycle in which states change and nothing
moves). Round-robin searches use a partial-order reduction (``--no-reduction``: every
interleaving). Exit status: 0 all hold, 1 one is violated, 3 none violated but one undecided
(``--max-states`` reached).
"""

from __future__ import annotations

import argparse
import json
import sys

from ca_env.verify.explore import (
    DEFAULT_MAX_STATES,
    SCHEDULERS,
    Explorer,
    TerrainZones,
    VerifyError,
    default_max_states,
)
from ca_env.verify.report import (
    HOLDS,
    PROPERTIES,
    UNKNOWN_BOUND,
    VIOLATED,
    Trace,
    VerifyResult,
    format_trace,
    save_trace_gif,
    verify,
)

__all__ = [
    "HOLDS",
    "PROPERTIES",
    "UNKNOWN_BOUND",
    "VIOLATED",
    "Explorer",
    "TerrainZones",
    "Trace",
    "VerifyError",
    "VerifyResult",
    "add_parser",
    "default_max_states",
    "format_trace",
    "verify",
]

EXIT_VIOLATED = 1
EXIT_UNKNOWN = 3


def _max_states(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--max-states must be an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"--max-states must be >= 1, got {value}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ca-env verify``."""
    from ca_env.core.terrain import terrain_spec_help

    p = sub.add_parser(
        "verify",
        help="prove or refute a rule set on every schedule, for a small robot",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--rules", default="five", help="five, eight, twentytwo or a path to a .rules file")
    p.add_argument("--shape", required=True, help="robot block WxH, e.g. 4x2 (keep it small)")
    p.add_argument("--terrain", default="flat", help=terrain_spec_help())
    p.add_argument("--scheduler", default="round-robin", choices=list(SCHEDULERS))
    p.add_argument(
        "--max-states",
        type=_max_states,
        default=None,
        help=f"stop after this many states (default: the memory bound CA_ENV_MAX_BYTES over 200 bytes a state, "
        f"at most {DEFAULT_MAX_STATES:,}); "
        "then every undecided verdict is 'unknown (bound reached)'",
    )
    p.add_argument(
        "--reference", action="store_true", help="use the slow Python search (the compiled one's cross-check)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    p.add_argument(
        "--no-reduction",
        action="store_true",
        help="explore every interleaving (round-robin): no partial-order reduction (same verdicts, "
        "many more states)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object (with counterexamples)")
    p.add_argument("--trace-gif", metavar="PATH", help="write the first counterexample as a GIF")
    p.add_argument("--quiet", action="store_true", help="verdicts only, no counterexample frames")
    p.set_defaults(handler=cmd_verify)


def cmd_verify(args: argparse.Namespace) -> int:

    progress = None if args.no_progress else _Progress()
    try:
        result = verify(
            args.rules,
            args.shape,
            args.terrain,
            args.scheduler,
            args.max_states,
            args.reference,
            progress,
            reduce=not args.no_reduction,
        )
    except VerifyError as exc:
        raise VerifyError(str(exc)) from None
    finally:
        if progress is not None:
            progress.close()
    if args.trace_gif:
        if not result.traces:
            raise VerifyError(f"--trace-gif {args.trace_gif}: nothing to draw, no property was violated")
        first = next(iter(result.traces.values()))
        save_trace_gif(first, result.terrain_obj, args.trace_gif)
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        print(summary_line(result))
        if not args.quiet:
            for trace in result.traces.values():
                print()
                print(format_trace(trace, result.terrain_obj))
    if result.any_violated:
        return EXIT_VIOLATED
    return 0 if result.all_hold else EXIT_UNKNOWN


def summary_line(result: VerifyResult) -> str:
    v = result.verdicts
    return (
        f"{result.rules} on {result.shape} over {result.terrain} ({result.scheduler}): "
        f"{result.states} states, {result.transitions} transitions"
        f"{'' if result.complete else ' (bound reached)'}; "
        f"safety {v['safety']}, deadlock-free {v['deadlock_free']}, progress {v['progress']}, "
        f"grounded {v['grounded']}, livelock-free {v['livelock_free']}; "
        f"{result.seconds:.2f} s, {result.states_per_second:.0f} states/s, "
        f"{result.bytes_per_state:.0f} bytes/state"
    )


class _Progress:
    """One stderr line, rewritten in place on a terminal (a new line every 10 s otherwise).

    Why: a 5x4 search runs for minutes; silence is indistinguishable from a hang.
    """

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.shown = False
        self.last = 0.0

    def __call__(self, info: dict) -> None:
        if not self.tty and info["seconds"] - self.last < 10.0:
            return
        self.last = info["seconds"]
        line = (
            f"verify: {info['states']:,} states, {info['transitions']:,} transitions, "
            f"{info['frontier']:,} to expand, {info['seconds']:.0f} s"
        )
        if self.tty:
            sys.stderr.write("\r" + line + "\x1b[K")
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()
        self.shown = False
