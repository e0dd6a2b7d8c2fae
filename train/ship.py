"""Copy a trained checkpoint into ``baselines/learned/`` as a named leaderboard entry.

Sets how the benchmark should run it (``deterministic`` or sampled) inside the zip's
``ca_env.json`` and beside it, and, for a deterministic 3x3 policy, writes its rule file
(``<name>.rules``: the network tabulated on all 6,561 inputs). Example::

    .venv/bin/python train/ship.py runs/x/model.zip baselines/learned/mppo-spaced-shield-r1.zip
    .venv/bin/python train/ship.py runs/y/model.zip baselines/learned/mppo-sync-shield-r1.zip --sampled
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import zipfile
from pathlib import Path


def ship(src: Path, dst: Path, deterministic: bool = True) -> dict:
    from ca_env.policies.checkpoint import CONFIG_MEMBER, read_checkpoint_config
    from ca_env.policies.learned import LearnedPolicy

    meta = read_checkpoint_config(src)
    meta["deterministic"] = deterministic
    meta["shipped_from"] = str(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(".tmp")
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.namelist():
            if item != CONFIG_MEMBER:
                zout.writestr(item, zin.read(item))
        zout.writestr(CONFIG_MEMBER, json.dumps(meta, indent=2, sort_keys=True))
    shutil.move(tmp, dst)
    side = src.with_suffix(".json")
    if side.is_file():  # keeps the training report (throughput, evaluation) written by finish()
        report = json.loads(side.read_text(encoding="utf-8")).get("training")
        meta = {**meta, "training": report or meta.get("training")}
    dst.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    policy = LearnedPolicy.load(dst)
    if deterministic and policy.radius == 1:
        from ca_env.policies.table import LookupTablePolicy

        LookupTablePolicy.from_policy(policy, name=dst.stem).save_rules(
            dst.with_suffix(".rules"),
            comment=f"{dst.name}: {meta['algo']} policy tabulated on every 3x3 input",
        )
    return meta


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="checkpoint written by a train/ script")
    parser.add_argument("dst", type=Path, help="destination .zip (its stem is the policy's name)")
    parser.add_argument("--sampled", action="store_true", help="run it as a sampled (stochastic) controller")
    args = parser.parse_args(argv)
    ship(args.src, args.dst, deterministic=not args.sampled)
    print(f"shipped {args.src} -> {args.dst}")


if __name__ == "__main__":
    main(sys.argv[1:])
