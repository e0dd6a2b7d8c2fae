"""What ``ca-env simulate --runtime messages`` runs (ca_env/cli.py only dispatches here)."""

from __future__ import annotations

import argparse

from ca_env.core import strict_json
from ca_env.runtime.runner import DEFAULT_TIME_UNIT, RunConfig, run_messages

#: bytes the message runtime takes per module at its peak (actors, their locks and inboxes, the
#: messages of a round in flight), measured at 5 kB a module on 10000x2 with margin: a shape is
#: checked against the memory bound with it before any actor exists
RUNTIME_MODULE_BYTES = 16 * 1024


def validate_runtime_args(args: argparse.Namespace) -> None:
    """One clear ValueError for a flag the message runtime cannot run with, before it starts:
    a loss outside [0, 1] (or not a number), a crash count that leaves no module alive, a
    shape over the memory bound, a time unit that is not a positive number."""
    import math

    from ca_env.core.limits import check_bytes
    from ca_env.core.world import parse_shape

    loss = getattr(args, "loss", 0.0)
    if not (isinstance(loss, int | float) and math.isfinite(loss) and 0.0 <= loss <= 1.0):
        raise ValueError(f"--loss is a probability in [0, 1], got {loss!r}")
    modules = parse_shape(args.shape).modules
    crash = getattr(args, "crash", 0)
    if not 0 <= crash < modules:
        raise ValueError(
            f"--crash must be in [0, {modules - 1}] for a {args.shape} robot ({modules} modules: at least one "
            f"must stay alive), got {crash}"
        )
    time_unit = getattr(args, "time_unit", DEFAULT_TIME_UNIT)
    if not (isinstance(time_unit, int | float) and math.isfinite(time_unit) and time_unit > 0):
        raise ValueError(f"--time-unit must be a positive number of seconds, got {time_unit!r}")
    cells = modules * (4 if getattr(args, "meta", False) else 1)
    check_bytes(
        cells * RUNTIME_MODULE_BYTES, f"the message runtime of a {args.shape} robot ({cells} module actors)"
    )


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The RunConfig of the ``simulate`` flags (the runtime's own flags have defaults)."""
    if args.scheduler not in ("round-robin", "async"):
        raise ValueError("--runtime messages runs asynchronously; --scheduler sync is not supported")
    validate_runtime_args(args)
    return RunConfig(
        rules=args.rules,
        shape=args.shape,
        terrain=args.terrain,
        rounds=args.rounds,
        seed=args.seed,
        sync=not getattr(args, "no_sync", False),
        loss=getattr(args, "loss", 0.0),
        crash=getattr(args, "crash", 0),
        meta=getattr(args, "meta", False),
        dead_as=getattr(args, "dead_as", "module"),
        flood=getattr(args, "flood", None) or ("hops" if _modules_as_actors(args) else "collapsed"),
    )


def _modules_as_actors(args: argparse.Namespace) -> bool:
    return getattr(args, "ray_actors", "runs") == "modules"


def simulate_messages(args: argparse.Namespace) -> int:
    """Run one simulation on the message runtime and print it (one JSON object with --json)."""
    cfg = config_from_args(args)
    backend = getattr(args, "backend", "asyncio")
    if _modules_as_actors(args):
        if backend != "ray":
            raise ValueError("--ray-actors modules needs --backend ray")
        from ca_env.runtime.ray_actors import run_on_ray_actors

        out = run_on_ray_actors(cfg, time_unit=getattr(args, "time_unit", DEFAULT_TIME_UNIT))
    elif backend == "ray":
        from ca_env.runtime.ray_backend import run_on_ray

        out = run_on_ray([cfg])[0]
        out["ray_actors"] = "runs"
    else:
        out = run_messages(cfg)
    out["backend"] = backend
    if args.json:
        print(strict_json.dumps(out))
    else:
        print(
            f"{out['rules']} on {out['shape']} (messages runtime, seed {out['seed']}): "
            f"{out['rounds']} rounds, velocity {out['velocity']:.4f}, {out['moves']} moves, "
            f"{out['splits']} splits, {out['messages_per_move']:.0f} messages/move, "
            f"{out['lock_waits_per_move']:.2f} lock waits/move"
            + (
                f", {len(out['actors'])} module actors, {out['wall_seconds']:.1f} s, "
                f"{out['ray_calls_per_second']:.0f} Ray calls/s"
                if out.get("ray_actors") == "modules"
                else ""
            )
        )
    return 0


def add_runtime_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of the message runtime, added to ``ca-env simulate``."""
    p.add_argument(
        "--runtime",
        default="core",
        choices=["core", "messages"],
        help="core: the batched kernels; messages: modules as actors that only talk to neighbours",
    )
    p.add_argument(
        "--backend",
        default="asyncio",
        choices=["asyncio", "ray"],
        help="messages runtime: the in-process virtual-time loop, or Ray workers",
    )
    p.add_argument(
        "--ray-actors",
        default="runs",
        choices=["runs", "modules"],
        help="--backend ray: each run one actor (virtual time, same result per seed), or every "
        "module its own actor and the physics one more (real time and asynchrony; --flood hops)",
    )
    p.add_argument(
        "--time-unit",
        type=float,
        default=DEFAULT_TIME_UNIT,
        help="--ray-actors modules: seconds per unit of virtual time (sleeps, time-outs)",
    )
    p.add_argument("--no-sync", action="store_true", help="messages runtime: turn the local synchronizer off")
    p.add_argument(
        "--loss", type=float, default=0.0, help="messages runtime: probability a hop loses a message"
    )
    p.add_argument("--crash", type=int, default=0, help="messages runtime: modules that crash at round 10")
    p.add_argument("--meta", action="store_true", help="messages runtime: each cell is a 2x2 meta-module")
    p.add_argument(
        "--dead-as",
        default="module",
        choices=["module", "obstacle"],
        help="messages runtime: what the rules see in a module suspected dead",
    )
    p.add_argument(
        "--flood",
        default=None,
        choices=["collapsed", "hops"],
        help="messages runtime: the sense flood in one compiled step, or one event per hop "
        "(reference); default collapsed, hops with --ray-actors modules (which needs it)",
    )
