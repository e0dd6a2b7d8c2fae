"""# Put your own policy on the board: train, save a state_dict, `ca-env bench submit`

A training script of your own saves what cleanrl-style scripts save: `torch.save(agent.state_dict())`.
`ca-env bench submit` takes that file with a small JSON beside it that says which tensors are the
actor (`"prefix": "actor."`), what the network saw (`env_kwargs.obs_range`) and which shield it
was trained with. It evaluates the policy on the benchmark suite into a copy of the committed
board (under `--out`), and prints its rank, score and 95% interval among the reference policies;
the leaderboard files (LEADERBOARD.md, index.html, leaderboard.json, plots) are written there too.
Other kinds go the same way: a rule file, a checkpoint of `train/`, a plain SB3 `model.save()` zip,
or a Python callable `module:function`.

Run it (the defaults are a small budget: a few seconds of training, one task of the suite; a
policy that walks needs millions of agent-steps, see `train/torch_ppo.py`):

```sh
.venv/bin/python tutorials/submit_a_policy.py --out tutorial-out/submit --iterations 20
```

It prints the training, the exact `ca-env bench submit` command, the board and the policy's place.
Without `--tasks` the submission covers every task and seed of the suite (the board then ranks it
as complete).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical

import ca_env
from ca_env.bench.submit import board_suites, committed_board
from ca_env.bench.suite import DEFAULT_SUITE
from ca_env.cli import main as ca_env_cli

#: what the network sees and which moves it may take: recorded in the JSON beside the weights
ENV_KWARGS = {"obs_range": 1, "shield": "local"}


class Agent(nn.Module):
    """cleanrl's actor-critic: the actor is Linear, Tanh, Linear (what the JSON's prefix names)."""

    def __init__(self, obs_size: int, num_actions: int) -> None:
        super().__init__()
        self.actor = nn.Sequential(nn.Linear(obs_size, 64), nn.Tanh(), nn.Linear(64, num_actions))
        self.critic = nn.Sequential(nn.Linear(obs_size, 64), nn.Tanh(), nn.Linear(64, 1))


def train(iterations: int, num_steps: int, seed: int) -> Agent:
    """A few iterations of advantage actor-critic on a 4x2 robot (every module one agent)."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    env = ca_env.make("ca_env/Locomotion-v1", shape="4x2", max_cycles=50, **ENV_KWARGS)
    agents = env.possible_agents
    space = env.observation_space(agents[0])["observation"]
    agent = Agent(int(np.prod(space.shape)), int(env.action_space(agents[0]).n))
    opt = torch.optim.Adam(agent.parameters(), lr=1e-3)
    obs, _ = env.reset(seed=seed)
    for it in range(iterations):
        logps, values, rewards = [], [], []
        for _ in range(num_steps):
            live = env.agents
            x = torch.from_numpy(np.stack([obs[a]["observation"].ravel() for a in live]).astype(np.float32))
            m = torch.from_numpy(np.stack([obs[a]["action_mask"] for a in live]))
            dist = Categorical(logits=agent.actor(x).masked_fill(m == 0, -1e9))
            act = dist.sample()
            obs, rew, terms, truncs, _ = env.step({a: int(act[i]) for i, a in enumerate(live)})
            logps.append(dist.log_prob(act).mean())
            values.append(agent.critic(x).mean())
            rewards.append(float(np.mean([rew[a] for a in live])))
            if any(terms.values()) or any(truncs.values()):
                obs, _ = env.reset()
        returns = torch.tensor(np.cumsum(rewards[::-1])[::-1].copy(), dtype=torch.float32)
        value = torch.stack(values)
        adv = (returns - value).detach()
        loss = -(torch.stack(logps) * adv).mean() + 0.5 * (returns - value).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        print(f"iteration {it + 1}: mean team reward/step {np.mean(rewards):+.4f}")
    env.close()
    return agent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].lstrip("# "))
    parser.add_argument("--out", type=Path, default=Path("tutorial-out/submit"))
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--num-steps", type=int, default=64, help="env steps per iteration")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--tasks",
        nargs="*",
        default=["flat-4x3"],
        help="the budget: tasks of the suite (flat-4x3: suite v2's test split, which the score is over)",
    )
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    agent = train(args.iterations, args.num_steps, args.seed)
    weights = args.out / "agent.pt"
    torch.save(agent.state_dict(), weights)  # what your own script saves
    network = {"prefix": "actor.", "activation": "tanh", "env_kwargs": {"obs_range": ENV_KWARGS["obs_range"]}}
    weights.with_suffix(".json").write_text(json.dumps({**network, "shield": ENV_KWARGS["shield"]}, indent=2))
    print(f"saved {weights} and {weights.with_suffix('.json')}")

    # the default suite, unless the committed board has no reference results of it yet
    held = board_suites(committed_board())
    suite = DEFAULT_SUITE if DEFAULT_SUITE in held else held[-1]
    print(f"suite {suite} (the committed board holds {', '.join(held)})")
    command = [
        "bench",
        "submit",
        str(weights),
        "--suite",
        suite,
        "--out",
        str(args.out / "board"),
        "--no-progress",
    ]
    if args.tasks:
        command += ["--tasks", *args.tasks]
    print("$ ca-env " + shlex.join(command), flush=True)
    code = ca_env_cli(command)
    if code:
        raise SystemExit(code)


if __name__ == "__main__":
    main()
