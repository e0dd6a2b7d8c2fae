"""# Train a MaskablePPO controller and put it on the leaderboard

Every module runs the same small network on its own 3x3 neighbourhood (parameter sharing). The
batched SB3 `VecEnv` of `ca_env.make_vec` gives one slot per module of each world and answers
`env_method("action_masks")`, so sb3-contrib's MaskablePPO only ever samples legal moves.
The checkpoint is an ordinary SB3 zip with one extra member, `ca_env.json`, that records the
env kwargs the network saw; with it the benchmark can rebuild the exact observation encoding
and score the controller under the paper's semantics like any rule set.

Run it (the defaults are a smoke-sized budget, well under a minute; a controller that walks
needs about 3 million agent-steps, see `train/maskable_ppo.py` and `baselines/README.md`):

```sh
.venv/bin/python tutorials/maskable_ppo_to_leaderboard.py --out tutorial-out/ --timesteps 4000
```

It prints the training speed, where the checkpoint went, the controller's score next to the
5-rule set's on one task of suite v0, and the leaderboard file it wrote. To put a checkpoint on
the project's own board, run `ca-env bench run --policy PATH.zip` without `--db`/`--out`.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")  # spinning OpenMP threads lose on shared cores

import ca_env
from ca_env.cli import main as ca_env_cli
from ca_env.policies import make_policy
from ca_env.policies.checkpoint import write_checkpoint_meta

ENV_ID = "ca_env/Locomotion-v0"
#: what the network sees and is rewarded for; stored in the checkpoint so evaluation matches
ENV_KWARGS = {
    "shape": "3x2",
    "terrain": "flat",
    "obs_range": 1,  # 3x3 windows: such a policy also tabulates into a rule file
    "schedule": "spaced",  # each round one sequential schedule: no split from two movers at once
    "shield": "local",  # mask every move that could split the robot as far as 3x3 can tell
    "progress_weight": 10.0,
    "split_penalty": 10.0,
    "terminate_on_split": True,
    "max_cycles": 100,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].lstrip("# "))
    parser.add_argument("--out", default="tutorial-out", help="folder for the checkpoint and the board")
    parser.add_argument("--timesteps", type=int, default=4000, help="agent-steps to train")
    parser.add_argument("--task", default="flat-3x2", help="task of suite v0 to score on")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    import torch
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.vec_env import VecMonitor

    torch.set_num_threads(1)
    # 1. 8 worlds x 6 modules = 48 VecEnv slots, stepped together by the batched core.
    env = VecMonitor(ca_env.make_vec(ENV_ID, num_worlds=8, seed=0, **ENV_KWARGS))
    model = MaskablePPO(
        "MlpPolicy", env, n_steps=16, batch_size=256, n_epochs=2, gamma=0.98, seed=0, verbose=0
    )
    start = time.perf_counter()
    model.learn(args.timesteps)
    wall = time.perf_counter() - start
    print(f"trained {model.num_timesteps} agent-steps in {wall:.1f} s ({model.num_timesteps / wall:.0f}/s)")
    env.close()

    # 2. Save: the SB3 zip, then ca_env.json inside it (and beside it as mppo-tutorial.json).
    path = out / "mppo-tutorial.zip"
    model.save(path)
    write_checkpoint_meta(
        path, {"algo": "maskable_ppo", "env_id": ENV_ID, "env_kwargs": ENV_KWARGS, "shield": "local"}
    )
    print(f"checkpoint: {path}")

    # 3. The checkpoint is a policy like any other (`make_policy` also takes 'five', a .rules path...).
    policy = make_policy(str(path))
    print(f"loaded as a policy: {type(policy).__name__}, radius {policy.radius}")

    # 4. The benchmark: one task, its fixed seeds, the paper's random round-robin; results in
    #    SQLite, the board as Markdown + HTML. Here into the tutorial's folder, not leaderboard/.
    db, board = out / "results.sqlite", out / "board"
    common = ["--tasks", args.task, "--db", str(db), "--out", str(board), "--no-gifs", "--no-progress"]
    rc = ca_env_cli(["bench", "run", "--policy", str(path), "--policy", "five", "--workers", "1", *common])
    assert rc == 0, rc
    print(f"leaderboard written to {board / 'LEADERBOARD.md'}")


if __name__ == "__main__":
    main()
