"""# Train MAPPO with BenchMARL and score it on the benchmark

BenchMARL runs its algorithms on ca_env through the task `ca_env.envs.benchmarl.CaEnvTask`,
which builds the native TorchRL env of `ca_env.make_torchrl`: B worlds as the env's batch, the
50 modules of the 10x5 robot as one agent group with action masks, the global `state` for the
centralised critic. This script trains MAPPO (one actor shared by every module, a critic that
reads the state) with BenchMARL's own `Experiment`, prints the learning curve, exports the actor
as a ca_env policy file (`.pt`: tensors read back with `weights_only=True`, layout and env
settings as JSON, nothing unpickled) and scores it with the benchmark's protocol
(`ca_env.bench.protocol.evaluate`, the paper's random round-robin) next to the random policy.

The task config is the shipped `locomotion_spaced` (flat 10x5, `ca_env/Locomotion-v1` with one
step a round and the local shield: under v1's turns a round of this robot takes about 33 steps).

Run it (the defaults are a smoke-sized budget, about a minute; `docs/torchrl.md` shows a longer
run's curve and the command that made it):

```sh
.venv/bin/pip install -c constraints.txt -e ".[benchmarl]"
.venv/bin/python tutorials/benchmarl_mappo.py --out tutorial-out/ --iterations 2
```

Then `ca-env bench run --policy tutorial-out/mappo.pt` puts the controller on the board.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")  # spinning OpenMP threads lose on shared cores
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

from benchmarl.experiment import Callback  # noqa: E402 - the benchmarl extra


class Curve(Callback):
    """The mean return of the episodes that ended in each collected batch (BenchMARL pickles
    an experiment's callbacks, so this class lives at module level)."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[dict[str, float]] = []

    def on_batch_collected(self, batch) -> None:  # noqa: ANN001 - BenchMARL's hook
        done = batch.get(("next", "done"))[..., 0]
        returns = batch.get(("next", "agents", "episode_reward"))[..., 0].mean(-1)
        row = {"iteration": len(self.rows) + 1, "frames": self.experiment.total_frames}
        row["episodes"] = int(done.sum())
        row["mean_return"] = float(returns[done].mean()) if done.any() else float("nan")
        self.rows.append(row)
        print(
            f"iteration {row['iteration']}: {row['frames']} frames, {row['episodes']} episodes, "
            f"mean return {row['mean_return']:.2f}",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].lstrip("# "))
    parser.add_argument("--out", default="tutorial-out", help="folder for the policy, curve and logs")
    parser.add_argument("--iterations", type=int, default=2, help="collect-and-train iterations")
    parser.add_argument("--worlds", type=int, default=16, help="worlds collected at once")
    parser.add_argument("--frames", type=int, default=1600, help="env steps (x worlds) an iteration")
    parser.add_argument("--seed", type=int, default=0, help="the experiment's seed")
    parser.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate")
    parser.add_argument(
        "--cells", type=int, nargs="+", default=[64, 64], help="hidden widths of actor and critic"
    )
    parser.add_argument("--epochs", type=int, default=4, help="passes over each batch (minibatch iterations)")
    parser.add_argument("--task", default="flat-10x5", help="task of the benchmark suite to score on")
    parser.add_argument("--rounds", type=int, default=100, help="rounds of the scoring runs (task: 1000)")
    parser.add_argument("--eval-seeds", type=int, default=1, help="how many of the task's seeds to score")
    args = parser.parse_args()
    out = Path(args.out).resolve()
    (out / "benchmarl").mkdir(parents=True, exist_ok=True)

    import torch
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from ca_env.bench.protocol import evaluate
    from ca_env.bench.suite import DEFAULT_SUITE, get_suite
    from ca_env.envs.benchmarl import CaEnvTask, export_policy
    from ca_env.policies import RandomLegalPolicy, make_policy

    torch.set_num_threads(1)
    # 1. The task from its shipped yaml, BenchMARL's own algorithm and model configs.
    task = CaEnvTask.LOCOMOTION_SPACED.get_from_yaml()
    config = ExperimentConfig.get_from_yaml()
    config.prefer_continuous_actions = False  # ca_env's actions are discrete: 9 moves
    config.lr = args.lr
    config.max_n_iters = args.iterations
    config.on_policy_collected_frames_per_batch = args.frames
    config.on_policy_n_envs_per_worker = args.worlds
    config.on_policy_n_minibatch_iters = args.epochs
    config.on_policy_minibatch_size = max(1, args.frames // 4)
    config.evaluation = False  # scored below by the benchmark's protocol instead
    config.render = False
    config.loggers = ["csv"]
    config.create_json = False
    config.save_folder = str(out / "benchmarl")
    model = MlpConfig.get_from_yaml()  # Linear-Tanh-...-Linear (BenchMARL's default): exportable
    model.num_cells = list(args.cells)
    curve = Curve()

    experiment = Experiment(
        task=task,
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=model,
        critic_model_config=model,
        seed=args.seed,
        config=config,
        callbacks=[curve],
    )
    start = time.perf_counter()
    experiment.run()
    wall = time.perf_counter() - start
    agent_steps = experiment.total_frames * len(task.group_map(experiment.test_env)["agents"])
    print(f"trained {experiment.total_frames} frames ({agent_steps} agent-steps) in {wall:.1f} s")
    with (out / "curve.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(curve.rows[0]))
        writer.writeheader()
        writer.writerows(curve.rows)

    # 2. The actor as a ca_env policy file, loaded back the way the benchmark loads it.
    path = export_policy(experiment, out / "mappo.pt", extra={"tutorial": "tutorials/benchmarl_mappo.py"})
    policy = make_policy(str(path))
    print(f"policy: {path} ({type(policy).__name__}, obs_range {policy.radius}, shield {policy.shield})")

    # 3. The benchmark's protocol: the task's world under the paper's random round-robin.
    suite_task = get_suite(DEFAULT_SUITE).task(args.task)
    if args.rounds:
        suite_task = dataclasses.replace(suite_task, kwargs={**suite_task.kwargs, "max_cycles": args.rounds})
    scores = {}
    for name, candidate in (("mappo", policy), ("random", RandomLegalPolicy())):
        rows = [evaluate(candidate, suite_task, seed).metrics for seed in suite_task.seeds[: args.eval_seeds]]
        scores[name] = {
            "velocity": sum(r.velocity for r in rows) / len(rows),
            "connected_share": sum(r.connected_share for r in rows) / len(rows),
            "seeds": len(rows),
            "rounds": suite_task.rounds,
        }
        print(
            f"benchmark {args.task} ({suite_task.rounds} rounds, {len(rows)} seed(s)): {name} velocity "
            f"{scores[name]['velocity']:.4f} cells/round, connected {scores[name]['connected_share']:.2f}"
        )
    (out / "scores.json").write_text(json.dumps(scores, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
