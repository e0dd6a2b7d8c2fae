"""# The ParallelEnv from cleanrl-style code: PPO in one file, every module an agent

`ca_env.make(id)` is a PettingZoo `ParallelEnv`: `reset` and `step` take and return dicts keyed
by agent (`module_0`, `module_1`, ...). Every module is alike, so cleanrl's multi-agent recipe
applies unchanged: stack the agents' observations into one batch, run one shared network, and
treat each agent as one more environment of the rollout. Each observation carries its
`action_mask`; the policy puts -inf on the masked logits, so it never proposes an illegal move.

Run it (the defaults are smoke-sized, about 20 s; raise `--iterations` to learn anything):

```sh
.venv/bin/python tutorials/cleanrl_parallel_env.py --iterations 3
```

It prints, per iteration, the mean team reward per step and the policy's entropy.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical

import ca_env


class Agent(nn.Module):
    """One actor-critic shared by every module; the mask removes illegal moves."""

    def __init__(self, obs_size: int, num_actions: int) -> None:
        super().__init__()
        self.actor = nn.Sequential(nn.Linear(obs_size, 64), nn.Tanh(), nn.Linear(64, num_actions))
        self.critic = nn.Sequential(nn.Linear(obs_size, 64), nn.Tanh(), nn.Linear(64, 1))

    def dist(self, obs: torch.Tensor, mask: torch.Tensor) -> Categorical:
        logits = self.actor(obs).masked_fill(mask == 0, -1e9)
        return Categorical(logits=logits)


def stack(obs: dict, agents: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """The agents' dict observations as (N, obs) floats and (N, actions) masks."""
    x = np.stack([obs[a]["observation"].ravel() for a in agents]).astype(np.float32)
    m = np.stack([obs[a]["action_mask"] for a in agents])
    return torch.from_numpy(x), torch.from_numpy(m)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].lstrip("# "))
    parser.add_argument("--env-id", default="ca_env/Locomotion-v0")
    parser.add_argument("--shape", default="4x2")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--num-steps", type=int, default=64, help="env steps per rollout")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)

    env = ca_env.make(args.env_id, shape=args.shape, obs_range=1, shield="local", max_cycles=50)
    agents = env.possible_agents
    n = len(agents)
    space = env.observation_space(agents[0])["observation"]
    agent = Agent(int(np.prod(space.shape)), int(env.action_space(agents[0]).n))
    opt = torch.optim.Adam(agent.parameters(), lr=3e-4)
    gamma, lam, clip = 0.98, 0.95, 0.2

    obs, _ = env.reset(seed=args.seed)
    for it in range(args.iterations):
        buf: dict[str, list] = {k: [] for k in ("x", "m", "a", "logp", "v", "r", "done")}
        for _ in range(args.num_steps):
            x, m = stack(obs, agents)
            with torch.no_grad():
                d = agent.dist(x, m)
                a = d.sample()
                v = agent.critic(x).squeeze(-1)
            obs, rewards, terms, truncs, _ = env.step({ag: int(a[i]) for i, ag in enumerate(agents)})
            done = any(terms.values()) or any(truncs.values())
            for k, val in zip(("x", "m", "a", "logp", "v"), (x, m, a, d.log_prob(a), v), strict=True):
                buf[k].append(val)
            buf["r"].append(torch.tensor([rewards[ag] for ag in agents], dtype=torch.float32))
            buf["done"].append(torch.full((n,), float(done)))
            if done:  # every agent leaves at once (team truncation or a split), so reset the world
                obs, _ = env.reset()
        # GAE over the rollout, each module one trajectory (cleanrl's ppo.py, agents as envs)
        with torch.no_grad():
            next_v = agent.critic(stack(obs, agents)[0]).squeeze(-1)
        r, v, done = (torch.stack(buf[k]) for k in ("r", "v", "done"))
        adv = torch.zeros_like(r)
        last = torch.zeros(n)
        for t in reversed(range(args.num_steps)):
            nv = next_v if t == args.num_steps - 1 else v[t + 1]
            delta = r[t] + gamma * nv * (1 - done[t]) - v[t]
            last = delta + gamma * lam * (1 - done[t]) * last
            adv[t] = last
        ret = adv + v
        x, m, a, logp = (torch.cat(buf[k]) for k in ("x", "m", "a", "logp"))
        adv, ret = adv.flatten(), ret.flatten()
        for _ in range(4):  # epochs over the whole batch
            d = agent.dist(x, m)
            ratio = (d.log_prob(a) - logp).exp()
            norm = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg = -torch.min(ratio * norm, ratio.clamp(1 - clip, 1 + clip) * norm).mean()
            vf = 0.5 * (agent.critic(x).squeeze(-1) - ret).pow(2).mean()
            loss = pg + 0.5 * vf - 0.01 * d.entropy().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        print(f"iteration {it + 1}: mean team reward/step {r.mean():+.4f}, entropy {d.entropy().mean():.3f}")
    env.close()


if __name__ == "__main__":
    main()
