"""ca-env: simulate, verify, benchmark and search rule sets of lattice robots.

The table ``SUBCOMMANDS`` names every sub-command; only the one being run is imported.

Bad input (a malformed rule file, an impossible shape, an unknown terrain, an out-of-range
argument) prints one line ``ca-env: error: ...`` and exits with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import NoReturn, TextIO

EXIT_USAGE = 2
#: exit status of a run stopped by Ctrl-C (128 + SIGINT), after it printed what it had
EXIT_INTERRUPTED = 130
#: ``simulate`` shows a progress bar for runs of at least this many rounds (on a terminal)
PROGRESS_ROUNDS = 10_000


#: what a slow first run says (on a terminal) while numba compiles
COMPILE_NOTICE = (
    "ca-env: compiling the simulator's numba kernels (first run after an install only: about a minute "
    "on an idle 2-core machine, cached afterwards; `ca-env warmup` compiles them all at once)..."
)


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _positive(name: str, maximum: int | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"{name} must be >= 0, got {value}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"{name} must be at most {maximum}, got {value}")
        return value

    return parse


def _byte_count(text: str) -> int:
    from ca_env.core.limits import parse_bytes

    try:
        return parse_bytes(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"--max-bytes: {err}") from None


def package_version() -> str:
    """The package's version (``ca-env --version``): ``ca_env.__version__``, the one place it is
    written (pyproject reads it too)."""
    from ca_env import __version__

    return __version__


@contextlib.contextmanager
def compile_notice(
    stream: TextIO | None = None, after: float = 1.0, cold: bool | None = None
) -> Iterator[None]:
    """Print :data:`COMPILE_NOTICE` once to ``stream`` (stderr) if the block is still running
    after ``after`` seconds and numba's cache is ``cold`` (by default: the simulator's main
    kernel has no compiled version on disk yet, see :func:`ca_env.warmup.cache_is_cold`): the
    first run after an install compiles the kernels it needs (about a minute on a 2-core
    machine; later runs load them from numba's on-disk cache in about a second), and silence
    that long looks like a hang. Only on a terminal."""
    stream = sys.stderr if stream is None else stream
    timer = None
    if stream.isatty():
        if cold is None:
            from ca_env.warmup import cache_is_cold

            cold = cache_is_cold()
        if cold:
            timer = threading.Timer(after, lambda: print(COMPILE_NOTICE, file=stream, flush=True))
            timer.daemon = True
            timer.start()
    try:
        yield
    finally:
        if timer is not None:
            timer.cancel()


def add_simulate_parser(sub: argparse._SubParsersAction) -> None:
    from ca_env.core.limits import DEFAULT_MAX_BYTES, MAX_BYTES_ENV
    from ca_env.core.simulator import MAX_ROUNDS
    from ca_env.core.terrain import terrain_spec_help

    p = sub.add_parser(
        "simulate",
        help=SUBCOMMANDS["simulate"][0],
        description="Run a rule set under a scheduler and print metrics (see --json).",
    )
    p.add_argument("--rules", default="five", help="five, eight, twentytwo or a path to a .rules file")
    p.add_argument("--shape", default="10x5", help="robot block WxH or WxHxD (layers), e.g. 10x5x5")
    p.add_argument("--terrain", default="flat", help=terrain_spec_help())
    p.add_argument("--scheduler", default="round-robin", choices=["round-robin", "async", "sync"])
    p.add_argument(
        "--rounds",
        type=_positive("--rounds", maximum=MAX_ROUNDS),
        default=1000,
        help="rounds to run (Ctrl-C stops early and reports the rounds done)",
    )
    p.add_argument("--seed", type=_positive("--seed"), default=0)
    p.add_argument(
        "--support",
        default="none",
        choices=["none", "ground"],
        help="none: the paper's model (no gravity); ground: refuse a move that would leave no module "
        "touching the floor or an obstacle (airborne_rounds is counted either way)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object with the metrics")
    p.add_argument("--gif", metavar="PATH", help="write an animation of the run")
    p.add_argument("--gif-frames", type=_positive("--gif-frames"), default=150, help="most frames in the GIF")
    p.add_argument("--ascii", action="store_true", help="print the final state as text")
    p.add_argument(
        "--max-bytes",
        type=_byte_count,
        metavar="N",
        help=f"memory bound for the world, the terrain and the GIF, e.g. 4G (default: "
        f"${MAX_BYTES_ENV} or {DEFAULT_MAX_BYTES // 1024**3}G)",
    )
    from ca_env.runtime.cli import add_runtime_arguments

    add_runtime_arguments(p)
    p.set_defaults(handler=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    if args.runtime == "messages" and args.support != "none":
        raise CliError(
            "--support ground is a model option of the core simulator; the message runtime runs the paper's model (--support none)"
        )
    from ca_env.core.limits import MAX_BYTES_ENV

    saved = os.environ.get(MAX_BYTES_ENV)
    if args.max_bytes is not None:
        os.environ[MAX_BYTES_ENV] = str(args.max_bytes)
    try:
        if args.runtime == "messages":  # under the same memory bound (--max-bytes) as the core
            from ca_env.runtime.cli import simulate_messages

            return simulate_messages(args)
        return _simulate(args)
    finally:  # main() may be called again in this process (tests, notebooks)
        if saved is None:
            os.environ.pop(MAX_BYTES_ENV, None)
        else:
            os.environ[MAX_BYTES_ENV] = saved


#: largest width or height of a GIF frame in pixels (the format stores them in 16 bits)
GIF_MAX_PX = 65535
#: pixels per cell the GIF tries first, then smaller ones until the frames fit the memory bound
GIF_CELL_PX = (8, 4, 2, 1)


def _simulate(args: argparse.Namespace) -> int:
    from ca_env.core.limits import check_bytes
    from ca_env.core.render import frame_ranges, render_rgb
    from ca_env.core.simulator import Simulator
    from ca_env.rulelang import load_rules

    sim = Simulator(
        load_rules(args.rules),
        shape=args.shape,
        terrain=args.terrain,
        scheduler=args.scheduler,
        seed=args.seed,
        support=args.support,
    )
    world = sim.world
    interrupted = False
    snaps: list[tuple] = []
    if args.gif:  # the budget of the frames, before the run: at least the start window must fit
        every = max(1, -(-args.rounds // max(1, args.gif_frames)))
        n_snaps = -(-args.rounds // every) + 1
        check_bytes(n_snaps * world.modules * 25, f"{n_snaps} GIF snapshots")
        start = (world.pos[0].copy(), world.state[0].copy())
        xr, yr = frame_ranges([start[0]], world.terrain)
        smallest = render_rgb(*start, world.terrain, cell_px=1, x_range=xr, y_range=yr)
        check_bytes(
            2 * n_snaps * smallest.nbytes,
            f"a GIF of {n_snaps} frames of at least {smallest.shape[1]}x{smallest.shape[0]} px "
            "(fewer with --gif-frames)",
        )
        snaps.append(start)
    with _progress_bar(args.rounds) as progress:
        try:
            if args.gif:
                while sim.rounds < args.rounds:
                    done = sim.rounds
                    sim.run(min(every, args.rounds - done), functools.partial(_shifted, progress, done))
                    snaps.append((world.pos[0].copy(), world.state[0].copy()))
            else:
                sim.run(args.rounds, progress)
        except KeyboardInterrupt:
            interrupted = True
            if args.gif and (not snaps or sim.rounds > 0):
                snaps.append((world.pos[0].copy(), world.state[0].copy()))
    _print_summary(sim, args, interrupted)  # first: a GIF that cannot be written loses no result
    status = EXIT_INTERRUPTED if interrupted else 0
    if args.gif:
        try:
            note = _write_gif(snaps, world.terrain, args.gif)
        except KeyboardInterrupt:
            print(f"ca-env: interrupted while writing {args.gif}; no GIF written", file=sys.stderr)
            return EXIT_INTERRUPTED
        except (CliError, OSError) as exc:
            print(f"ca-env: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        if note:
            print(f"ca-env: {note}", file=sys.stderr)
    if interrupted:
        print(f"ca-env: interrupted after {sim.rounds} of {args.rounds} rounds", file=sys.stderr)
    return status


def _write_gif(snaps: list[tuple], terrain, path: str) -> str:
    """Write ``snaps`` as a GIF that fits the memory bound and the format: the largest cell size
    of :data:`GIF_CELL_PX` that fits, else 1 px cells and every k-th frame (the last kept).
    Returns a note on what was scaled down, or ''. A window too wide for any GIF is a CliError."""
    from ca_env.core.limits import max_bytes
    from ca_env.core.render import frame_ranges, render_rgb, save_gif

    xr, yr = frame_ranges([p for p, _ in snaps], terrain)
    one = render_rgb(snaps[0][0], snaps[0][1], terrain, cell_px=1, x_range=xr, y_range=yr)
    height, width = one.shape[:2]
    if max(width, height) > GIF_MAX_PX:
        raise CliError(
            f"the GIF window is {width}x{height} cells, larger than a GIF frame may be ({GIF_MAX_PX} px); "
            "no GIF written (fewer --rounds)"
        )
    budget = max_bytes()
    fits = [
        c
        for c in GIF_CELL_PX
        if c * max(width, height) <= GIF_MAX_PX and 2 * len(snaps) * c * c * one.nbytes <= budget
    ]
    cell_px, keep, note = (fits[0] if fits else 1), snaps, ""
    if not fits:  # even 1 px cells are too many bytes: keep every k-th frame
        most = max(2, budget // (2 * one.nbytes))
        step = -(-len(snaps) // most)
        keep = snaps[::step] if (len(snaps) - 1) % step == 0 else [*snaps[::step], snaps[-1]]
        note = f"{path}: {len(keep)} of {len(snaps)} frames kept to fit the memory bound"
    elif cell_px != GIF_CELL_PX[0]:
        note = f"{path}: {cell_px} px cells to fit the memory bound and the GIF format"
    frames = [render_rgb(p, s, terrain, cell_px=cell_px, x_range=xr, y_range=yr) for p, s in keep]
    save_gif(frames, path)
    return note


def _shifted(progress: Callable[[int], None], offset: int, done: int) -> None:
    progress(offset + done)


@contextlib.contextmanager
def _progress_bar(rounds: int) -> Iterator[Callable[[int], None]]:
    """A callback ``progress(rounds_done)`` drawing a tqdm bar on stderr for long runs on a
    terminal (tqdm turns itself off elsewhere); a no-op otherwise."""
    if rounds < PROGRESS_ROUNDS:
        yield lambda done: None
        return
    from tqdm import tqdm

    with tqdm(total=rounds, unit="round", disable=None, delay=1.0, leave=False) as bar:

        def update(done: int) -> None:
            bar.update(done - bar.n)

        yield update


def _print_summary(sim, args: argparse.Namespace, interrupted: bool) -> None:
    from ca_env.core import strict_json
    from ca_env.core.render import render_ascii

    world = sim.world
    summary = sim.summary()
    if args.json:
        out = {
            "rules": sim.rules.name,
            "shape": str(world.shape),
            "terrain": world.terrain.spec,
            "scheduler": args.scheduler,
            "support": args.support,
            "seed": args.seed,
            **summary.as_dict(),
            "final_extent": list(summary.final_extent),
        }
        if interrupted:
            out["interrupted"] = True
        print(strict_json.dumps(out))
    else:
        split = summary.disconnected_round
        dead = summary.deadlock_round
        live = summary.livelock_round
        print(
            f"{sim.rules.name} on {world.shape} over {world.terrain.spec} ({args.scheduler}, seed {args.seed}): "
            f"{summary.rounds} rounds{' (interrupted)' if interrupted else ''}, velocity {summary.velocity:.4f}, {summary.moves} moves, "
            f"{'split at round ' + str(split) if split else 'never split'}, "
            f"{'deadlock at round ' + str(dead) if dead else 'no deadlock'}, "
            f"{'livelock at round ' + str(live) if live else 'no livelock'}, "
            f"{summary.airborne_rounds} airborne rounds"
        )
    if args.ascii:
        print(render_ascii(world.pos[0], world.state[0], world.terrain))


class _OneLineErrorParser(argparse.ArgumentParser):
    """argparse prints the whole usage block before an error; we promise one line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"ca-env: error: {self.prog}: {message}\n")


def add_warmup_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "warmup",
        help=SUBCOMMANDS["warmup"][0],
        description="Compile every numba kernel of ca_env once (into numba's on-disk cache), so that "
        "no later command waits for the compiler. Prints what it compiles and how long each part took.",
    )
    p.set_defaults(handler=cmd_warmup)


def cmd_warmup(args: argparse.Namespace) -> int:
    from ca_env.warmup import warmup

    warmup(report=lambda line: print(line, flush=True))
    return 0


def _add_verify_parser(sub: argparse._SubParsersAction) -> None:
    from ca_env.verify import add_parser

    add_parser(sub)


def _add_search_parser(sub: argparse._SubParsersAction) -> None:
    from ca_env.search import add_parser

    add_parser(sub)


def _add_bench_parser(sub: argparse._SubParsersAction) -> None:
    from ca_env.bench.cli import add_bench_parser

    add_bench_parser(sub)


#: Every sub-command: its one-line help and the function that registers its full parser (each
#: sets its own handler, and imports its module only when called). Only the command being run is
#: registered in full, so ``ca-env --help`` and ``ca-env simulate`` load nothing of ``bench`` or
#: ``search``, and a command whose optional extra is missing fails alone, with one line
#: (:func:`missing_extra`).
SUBCOMMANDS: dict[str, tuple[str, Callable[[argparse._SubParsersAction], None]]] = {
    "simulate": ("run a rule set on a robot and report what happened", add_simulate_parser),
    "verify": ("prove or refute a rule set on every schedule, for a small robot", _add_verify_parser),
    "bench": ("benchmark policies on a versioned suite and write the leaderboard", _add_bench_parser),
    "search": (
        "search for rule-set variants: mutate, screen in the simulator, verify survivors",
        _add_search_parser,
    ),
    "warmup": ("compile every numba kernel once, so no later command waits for it", add_warmup_parser),
}

#: top-level modules of the optional extras -> the extra that installs them
OPTIONAL_MODULES = {
    "matplotlib": "bench",
    "rliable": "bench",
    "pandas": "bench",
    "torch": "rl",
    "stable_baselines3": "rl",
    "sb3_contrib": "rl",
    "tyro": "rl",
    "tensorboard": "rl",
    "ray": "ray",
    "mkdocs": "docs",
    "torchrl": "torchrl",
    "tensordict": "torchrl",
    "benchmarl": "torchrl",
}


def missing_extra(exc: ModuleNotFoundError, command: str | None = None) -> str:
    """The one line for a module that is not installed: which extra brings it, or, for a module
    of ca_env itself, that the install is broken."""
    name = (exc.name or "").split(".")[0]
    what = f"`ca-env {command}`" if command else "this command"
    if name in OPTIONAL_MODULES:
        extra = OPTIONAL_MODULES[name]
        return f"{what} needs {name}, from the optional extra {extra!r}: pip install 'ca-env[{extra}]'"
    if name == "ca_env":
        return f"this install of ca-env lacks the module {exc.name} (a broken install: reinstall ca-env)"
    return f"{what} needs the module {exc.name!r}, which is not installed"


def _command_of(argv: Sequence[str]) -> str | None:
    """The sub-command an argument list names (the first argument not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser, with the full sub-parser of the command ``argv`` names (every command's full
    sub-parser when ``argv`` is None) and a one-line entry for each of the others."""
    parser = _OneLineErrorParser(prog="ca-env", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"ca-env {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    chosen = None if argv is None else _command_of(argv)
    for name, (help_, add) in SUBCOMMANDS.items():
        if argv is None or name == chosen:
            add(sub)
        else:
            sub.add_parser(name, help=help_)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser(argv).parse_args(argv)
    except ModuleNotFoundError as exc:
        print(f"ca-env: error: {missing_extra(exc, _command_of(argv))}", file=sys.stderr)
        return EXIT_USAGE
    from ca_env.core.limits import MAX_BYTES_ENV
    from ca_env.core.terrain import TerrainError
    from ca_env.core.world import ShapeError
    from ca_env.rulelang import RuleFileError

    try:
        if args.command == "warmup":  # says what it compiles itself
            return int(args.handler(args) or 0)
        with compile_notice():
            return int(args.handler(args) or 0)
    except (CliError, RuleFileError, TerrainError, ShapeError, ValueError, OSError) as exc:
        print(f"ca-env: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ModuleNotFoundError as exc:
        print(f"ca-env: error: {missing_extra(exc, _command_of(argv))}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        print(
            f"ca-env: error: out of memory (lower the input, or the bound {MAX_BYTES_ENV})", file=sys.stderr
        )
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("ca-env: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
