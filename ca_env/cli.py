"""The ``ca-env`` command line: the table :data:`SUBCOMMANDS` names every sub-command.

Bad input (a malformed rule file, an impossible shape, an unknown terrain, an out-of-range
argument) prints one line ``ca-env: error: ...`` and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

EXIT_USAGE = 2


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _positive(name: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"{name} must be >= 0, got {value}")
        return value

    return parse


def add_simulate_parser(sub: argparse._SubParsersAction) -> None:
    from ca_env.core.terrain import terrain_spec_help

    p = sub.add_parser(
        "simulate",
        help="run a rule set on a robot and report what happened",
        description="Run a rule set under a scheduler and print metrics (see --json).",
    )
    p.add_argument("--rules", default="five", help="five, eight, twentytwo or a path to a .rules file")
    p.add_argument("--shape", default="10x5", help="robot block WxH or WxHxD (layers), e.g. 10x5x5")
    p.add_argument("--terrain", default="flat", help=terrain_spec_help())
    p.add_argument("--scheduler", default="round-robin", choices=["round-robin", "async", "sync"])
    p.add_argument("--rounds", type=_positive("--rounds"), default=1000)
    p.add_argument("--seed", type=_positive("--seed"), default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object with the metrics")
    p.add_argument("--gif", metavar="PATH", help="write an animation of the run")
    p.add_argument("--gif-frames", type=_positive("--gif-frames"), default=150, help="most frames in the GIF")
    p.add_argument("--ascii", action="store_true", help="print the final state as text")
    from ca_env.runtime.cli import add_runtime_arguments

    add_runtime_arguments(p)
    p.set_defaults(handler=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    if args.runtime == "messages":
        from ca_env.runtime.cli import simulate_messages

        return simulate_messages(args)

    from ca_env.core.render import frame_ranges, render_ascii, render_rgb, save_gif
    from ca_env.core.simulator import Simulator
    from ca_env.rulelang import load_rules

    sim = Simulator(
        load_rules(args.rules),
        shape=args.shape,
        terrain=args.terrain,
        scheduler=args.scheduler,
        seed=args.seed,
    )
    world = sim.world
    if args.gif:
        every = max(1, -(-args.rounds // max(1, args.gif_frames)))
        snaps = [(world.pos[0].copy(), world.state[0].copy())]
        done = 0
        while done < args.rounds:
            step = min(every, args.rounds - done)
            sim.run(step)
            done += step
            snaps.append((world.pos[0].copy(), world.state[0].copy()))
        xr, yr = frame_ranges([p for p, _ in snaps], world.terrain)
        frames = [render_rgb(p, s, world.terrain, x_range=xr, y_range=yr) for p, s in snaps]
        save_gif(frames, args.gif)
    else:
        sim.run(args.rounds)
    summary = sim.summary()
    if args.json:
        out = {
            "rules": sim.rules.name,
            "shape": str(world.shape),
            "terrain": world.terrain.spec,
            "scheduler": args.scheduler,
            "seed": args.seed,
            **summary.as_dict(),
        }
        print(json.dumps(out))
    else:
        split = summary.disconnected_round
        dead = summary.deadlock_round
        print(
            f"{sim.rules.name} on {world.shape} over {world.terrain.spec} ({args.scheduler}, seed {args.seed}): "
            f"{summary.rounds} rounds, velocity {summary.velocity:.4f}, {summary.moves} moves, "
            f"{'split at round ' + str(split) if split else 'never split'}, "
            f"{'deadlock at round ' + str(dead) if dead else 'no deadlock'}"
        )
    if args.ascii:
        print(render_ascii(world.pos[0], world.state[0], world.terrain))
    return 0


class _OneLineErrorParser(argparse.ArgumentParser):
    """argparse prints the whole usage block before an error; we promise one line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"ca-env: error: {self.prog}: {message}\n")


def _add_verify_parser(sub: argparse._SubParsersAction) -> None:
    from ca_env.verify import add_parser

    add_parser(sub)


def _add_bench_parser(sub: argparse._SubParsersAction) -> None:
    from ca_env.bench.cli import add_bench_parser

    add_bench_parser(sub)


#: Every sub-command and the function that registers its parser (each sets its own handler).
SUBCOMMANDS: dict[str, Callable[[argparse._SubParsersAction], None]] = {
    "simulate": add_simulate_parser,
    "verify": _add_verify_parser,
    "bench": _add_bench_parser,
}


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineErrorParser(prog="ca-env", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS.values():
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ca_env.core.terrain import TerrainError
    from ca_env.core.world import ShapeError
    from ca_env.rulelang import RuleFileError

    try:
        return int(args.handler(args) or 0)
    except (CliError, RuleFileError, TerrainError, ShapeError, ValueError, OSError) as exc:
        print(f"ca-env: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
