"""Write a training run's learning curve (TensorBoard scalars) as the CSV the leaderboard plots.

The leaderboard's ``learning_curves.png`` reads ``baselines/learned/<name>.curve.csv`` (columns
``agent_steps,velocity,split_fraction``: the training episodes' mean eastward velocity and share
of episodes that split, in the env's own semantics, as ``train/common.py`` logs them). Example::

    .venv/bin/python train/curve_csv.py runs/ca_env-Locomotion-v0__maskable_ppo__0__*/ \\
        baselines/learned/mppo-sync-shield-r1.curve.csv --note "rerun of mppo_sync_shield_r1.sh"
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_scalars(run_dir: Path, tags: tuple[str, ...]) -> dict[str, dict[int, float]]:
    """tag -> {step: value} from every event file under run_dir."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, dict[int, float]] = {t: {} for t in tags}
    for events in sorted(run_dir.rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in tags:
            if tag in acc.Tags()["scalars"]:
                out[tag].update({e.step: e.value for e in acc.Scalars(tag)})
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a TensorBoard run directory written by train/")
    parser.add_argument("csv", type=Path, help="the CSV to write")
    parser.add_argument("--note", default="", help="a first comment line: where the run came from")
    args = parser.parse_args(argv)
    scalars = read_scalars(args.run_dir, ("episode/velocity", "episode/split_fraction"))
    steps = sorted(scalars["episode/velocity"])
    if not steps:
        raise SystemExit(f"{args.run_dir}: no episode/velocity scalars")
    with args.csv.open("w", newline="", encoding="utf-8") as fh:
        if args.note:
            fh.write(f"# {args.note}\n")
        w = csv.writer(fh)
        w.writerow(["agent_steps", "velocity", "split_fraction"])
        for s in steps:
            w.writerow(
                [
                    s,
                    f"{scalars['episode/velocity'][s]:.6g}",
                    f"{scalars['episode/split_fraction'].get(s, 0):.6g}",
                ]
            )
    print(f"wrote {len(steps)} points to {args.csv}")


if __name__ == "__main__":
    main()
