"""Torch-native PPO with action masks over the batched env's arrays (cleanrl style, one file).

One policy is shared by every module of every world. The rollout reads
:class:`ca_env.envs.batched.LatticeBatch` directly: each step's observations (B, N, C, k, k) int8
become one (B*N, C*k*k) float32 tensor in one numpy op, the masks one bool tensor, the logits
of masked actions -inf; rewards (B, N) and episode ends (B,) stay arrays. No per-slot Python, no
list of info dicts. Then GAE, the clipped PPO objective and an entropy bonus, minibatched.

The MDP is the env's (``schedule``, ``shield``, reward shaping are env options, set by the same
flags as ``train/maskable_ppo.py``). Worlds truncate at ``--max-cycles`` steps (bootstrapped from
the value of the last observation) or terminate on a split.

Agent-steps that have exactly one legal action (a module that can only stay: most interior
modules) have a zero policy gradient and zero entropy; ``--drop-forced`` (default on) leaves
them out of the policy/entropy terms of the update, which is most of its cost. They still feed
the value loss.

``--num-states 2`` gives each module one state bit, as the 22-rule set has: the action is
(move, new state), 18 of them, and the observation carries the neighbours' states.

The checkpoint is ``model.pt`` (``torch.save`` of the actor's state dict and the project's JSON
meta, read back with ``weights_only=True`` by :mod:`ca_env.policies.torch_native`) and the meta
beside it as ``model.json``; an r=1 stateless policy is also tabulated into ``model.rules``.
Example::

    .venv/bin/python train/torch_ppo.py --total-timesteps 3000000 --seed 0
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

try:
    from train import common
except ImportError:  # run as a script: python train/torch_ppo.py
    import common  # type: ignore[no-redef]


@dataclass
class Config(common.TrainConfig):
    """Torch-native masked PPO over LatticeBatch arrays, one policy shared by all modules."""

    exp_name: str = "torch_ppo"
    """name of the experiment (part of the run name)"""
    num_worlds: int = 64
    """worlds stepped together (B); a rollout is n_steps * B * N agent-steps"""
    num_states: int = 1
    """module states (2 = one state bit: actions are (move, new state))"""
    drop_forced: bool = True
    """leave agent-steps with a single legal action out of the policy and entropy terms (their
    gradient there is exactly zero); they still train the value function"""
    dedup: bool = True
    """run the MLPs once per distinct observation of a batch and gather the rows (exact: an MLP
    acts row by row, so logits, values and gradients are unchanged); a 3x3 window takes few
    distinct values, so the cost then scales with distinct windows, not with agent-steps"""
    anneal_lr: bool = False
    """linearly decay the learning rate to 0 over the run"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    log_every: int = 1
    """write TensorBoard scalars every this many updates (0: no TensorBoard)"""
    save_path: str = ""
    """checkpoint path (default runs_dir/run_name/model.pt)"""


def env_kwargs(cfg: Config) -> dict[str, Any]:
    return {**common.env_kwargs(cfg), "num_states": cfg.num_states}


def make_lattice(cfg: Config):
    """The LatticeBatch of the config (through the registered env id) and its max_cycles."""
    from ca_env.envs.registration import make_vec

    venv = make_vec(cfg.env_id, num_worlds=cfg.num_worlds, seed=cfg.seed, **env_kwargs(cfg))
    return venv.lattice, venv.max_cycles


def build_agent(obs_size: int, n_actions: int, widths: list[int], stay_bias: float):
    import torch
    from torch import nn

    def mlp(out: int, gain: float) -> nn.Sequential:
        layers: list[nn.Module] = []
        last = obs_size
        for w in widths:
            lin = nn.Linear(last, w)
            nn.init.orthogonal_(lin.weight, np.sqrt(2))
            nn.init.zeros_(lin.bias)
            layers += [lin, nn.Tanh()]
            last = w
        head = nn.Linear(last, out)
        nn.init.orthogonal_(head.weight, gain)
        nn.init.zeros_(head.bias)
        return nn.Sequential(*layers, head)

    class Agent(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor = mlp(n_actions, 0.01)
            self.critic = mlp(1, 1.0)
            with torch.no_grad():  # action 0 (and k*9: stay, any state) is "stay"
                self.actor[-1].bias[0::9] += stay_bias

    return Agent()


def distinct(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of one row per distinct row, inverse: row -> its distinct row) of (M, D) 0/1 int8
    observations, via packed bits (one sort of integers, not of rows)."""
    packed = np.packbits(obs.view(np.uint8), axis=1)
    width = -(-packed.shape[1] // 8) * 8
    if width != packed.shape[1]:
        packed = np.pad(packed, ((0, 0), (0, width - packed.shape[1])))
    if width == 8:
        keys = np.ascontiguousarray(packed).view(np.uint64)[:, 0]
    else:
        keys = np.ascontiguousarray(packed).view(np.dtype((np.void, width)))[:, 0]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


def masked_logits(logits, mask):
    import torch

    return logits.masked_fill(~mask, -torch.inf)


class Groups:
    """A rollout's rows grouped once: distinct observations (``table``, float32) and distinct
    (observation, mask, action) triples, with each row's index into both."""

    def __init__(self, obs, mask, act, logp_old) -> None:
        import torch

        first, inverse = distinct(obs.numpy())
        self.table = obs[torch.from_numpy(first)].float()
        self.row_obs = torch.from_numpy(inverse)
        bits = mask.numpy().astype(np.int64) @ (np.int64(1) << np.arange(mask.shape[1], dtype=np.int64))
        n_act = mask.shape[1]
        key = (inverse.astype(np.int64) << np.int64(n_act)) | bits
        key = key * n_act + act.numpy()
        _, gfirst, ginv = np.unique(key, return_index=True, return_inverse=True)
        gfirst_t = torch.from_numpy(gfirst)
        self.size = len(gfirst)
        self.row_group = torch.from_numpy(ginv.reshape(-1))
        self.obs_of = self.row_obs[gfirst_t]
        self.mask = mask[gfirst_t]
        self.act = act[gfirst_t]
        self.logp_old = logp_old[gfirst_t]


class Trainer:
    """The rollout buffer, the env and the agent; :meth:`cycle` is one rollout + one update."""

    def __init__(self, cfg: Config, writer: Any = None) -> None:
        import torch

        self.cfg, self.writer = cfg, writer
        torch.manual_seed(cfg.seed)
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self.lat, self.max_cycles = make_lattice(cfg)
        self.lat.reset(cfg.seed)
        b, n = self.lat.batch, self.lat.shape.modules
        self.B, self.N, self.M = b, n, b * n
        obs, mask, self.legal = self.lat.observe()
        self.obs_size = int(np.prod(obs.shape[2:]))
        self.n_actions = mask.shape[2]
        self.agent = build_agent(self.obs_size, self.n_actions, common.net_arch(cfg), cfg.stay_bias)
        self.optim = torch.optim.Adam(self.agent.parameters(), lr=cfg.learning_rate, eps=1e-5, foreach=True)
        T, M = cfg.n_steps, self.M
        self.buf_obs = torch.zeros((T, M, self.obs_size), dtype=torch.int8)
        self.buf_mask = torch.zeros((T, M, self.n_actions), dtype=torch.bool)
        self.buf_act = torch.zeros((T, M), dtype=torch.int64)
        self.buf_logp = torch.zeros((T, M))
        self.buf_val = torch.zeros((T, M))
        self.buf_rew = torch.zeros((T, M))
        self.buf_done = torch.zeros((T, M))  # 1: the episode ended after this step (no bootstrap)
        self._set_obs(obs, mask)
        self.agent_steps = 0
        self.updates = 0
        self.episodes: list[tuple[float, float, float]] = []  # (velocity, split, rounds) of ended worlds
        self.history: list[dict[str, float]] = []

    def _set_obs(self, obs: np.ndarray, mask: np.ndarray) -> None:
        import torch

        self.obs = torch.from_numpy(obs.reshape(self.M, -1))  # int8 view, no copy
        self.mask = torch.from_numpy(mask.reshape(self.M, -1).view(np.bool_))

    def collect(self) -> None:
        import torch

        cfg, lat = self.cfg, self.lat
        agent = self.agent
        with torch.no_grad():
            for t in range(cfg.n_steps):
                if cfg.dedup:
                    first, inverse = distinct(self.obs.numpy())
                    inv = torch.from_numpy(inverse)
                    x = self.obs[torch.from_numpy(first)].float()
                    logits = masked_logits(agent.actor(x)[inv], self.mask)
                    value = agent.critic(x).squeeze(1)[inv]
                else:
                    x = self.obs.float()
                    logits = masked_logits(agent.actor(x), self.mask)
                    value = agent.critic(x).squeeze(1)
                u = torch.rand(logits.shape, generator=self.rng).clamp_(1e-10, 1.0)
                action = (logits - torch.log(-torch.log(u))).argmax(1)  # Gumbel-max sample
                logp = torch.log_softmax(logits, 1).gather(1, action[:, None]).squeeze(1)
                self.buf_obs[t] = self.obs
                self.buf_mask[t] = self.mask
                self.buf_act[t], self.buf_logp[t], self.buf_val[t] = action, logp, value
                actions = action.numpy().reshape(self.B, self.N)
                obs, mask, self.legal, rewards, terminated, _ = lat.step(actions, self.legal)
                truncated = (lat.steps >= self.max_cycles) & ~terminated
                rew = torch.from_numpy(rewards.reshape(-1).astype(np.float32))
                done = terminated | truncated
                if done.any():
                    if truncated.any():  # bootstrap the cut-off tail from the last observation
                        rows = np.repeat(truncated, self.N)
                        last = torch.from_numpy(obs.reshape(self.M, -1)[rows]).float()
                        rew[torch.from_numpy(rows)] += cfg.gamma * agent.critic(last).squeeze(1)
                    for b in np.flatnonzero(done):  # finished worlds only
                        m = lat.metrics(int(b))
                        self.episodes.append((m["velocity"], float(m["components"] > 1), m["round"]))
                    lat.reset_worlds(done)
                    obs, mask, self.legal = lat.observe()
                self.buf_rew[t] = rew
                self.buf_done[t] = torch.from_numpy(np.repeat(done, self.N).astype(np.float32))
                self._set_obs(obs, mask)
            self.next_value = agent.critic(self.obs.float()).squeeze(1)
        self.agent_steps += cfg.n_steps * self.M

    def advantages(self):
        import torch

        cfg = self.cfg
        adv = torch.zeros_like(self.buf_rew)
        last = torch.zeros(self.M)
        for t in reversed(range(cfg.n_steps)):
            nxt = self.next_value if t == cfg.n_steps - 1 else self.buf_val[t + 1]
            live = 1.0 - self.buf_done[t]
            delta = self.buf_rew[t] + cfg.gamma * nxt * live - self.buf_val[t]
            last = delta + cfg.gamma * cfg.gae_lambda * live * last
            adv[t] = last
        return adv, adv + self.buf_val

    def update(self) -> dict[str, float]:
        import torch

        cfg, agent = self.cfg, self.agent
        adv, ret = self.advantages()
        obs = self.buf_obs.reshape(-1, self.obs_size)
        mask = self.buf_mask.reshape(-1, self.n_actions)
        act, logp_old = self.buf_act.reshape(-1), self.buf_logp.reshape(-1)
        adv, ret = adv.reshape(-1), ret.reshape(-1)
        total = obs.shape[0]
        eps = cfg.clip_range
        if cfg.dedup:
            groups = Groups(obs, mask, act, logp_old)

        def row_losses(i, j):
            """The textbook per-row losses (``--no-dedup``)."""
            logp_all = torch.log_softmax(masked_logits(agent.actor(obs[i].float()), mask[i]), 1)
            ratio = torch.exp(logp_all.gather(1, act[i, None]).squeeze(1) - logp_old[i])
            a = adv[i]
            a = (a - a.mean()) / (a.std() + 1e-8)
            pg = torch.max(-a * ratio, -a * ratio.clamp(1 - eps, 1 + eps)).mean()
            ent = -(logp_all.exp() * logp_all.masked_fill(~mask[i], 0.0)).sum(1).mean()
            v = agent.critic(obs[j].float()).squeeze(1)
            v_loss = 0.5 * ((v - ret[j]) ** 2).mean()
            with torch.no_grad():
                clip = ((ratio - 1).abs() > eps).float().mean()
                kl = ((ratio - 1) - torch.log(ratio)).mean()
            return pg, ent, v_loss, clip, kl

        def group_sums(rows_pi, rows_v):
            """For every minibatch of an epoch at once ((n_mb, rows) index tensors): the sums per
            group the grouped losses need, in a few ops over all rows."""
            g, n_mb = groups, rows_pi.shape[0]
            a = adv[rows_pi]
            a = (a - a.mean(1, keepdim=True)) / (a.std(1, keepdim=True) + 1e-8)
            key = (torch.arange(n_mb)[:, None] * g.size + g.row_group[rows_pi]).reshape(-1)
            pos = torch.zeros(n_mb * g.size).index_add_(0, key, a.clamp(min=0).reshape(-1))
            neg = torch.zeros(n_mb * g.size).index_add_(0, key, a.clamp(max=0).reshape(-1))
            cnt = torch.bincount(key, minlength=n_mb * g.size).float()
            u = len(g.table)
            vkey = (torch.arange(n_mb)[:, None] * u + g.row_obs[rows_v]).reshape(-1)
            r = ret[rows_v]
            nv = torch.bincount(vkey, minlength=n_mb * u).float()
            sv = torch.zeros(n_mb * u).index_add_(0, vkey, r.reshape(-1))
            rr = (r * r).sum(1)
            shape = (n_mb, -1)
            return (pos.view(shape), neg.view(shape), cnt.view(shape), nv.view(shape), sv.view(shape), rr,
                    rows_pi.shape[1], rows_v.shape[1])  # fmt: skip

        def group_losses(sums, k):
            """The same losses summed per group of identical (observation, mask, action) rows:
            they share logits, the old log-probability and so the ratio, and the clipped
            objective of a group is its positive advantages times min(r, 1+eps) plus its negative
            ones times max(r, 1-eps); the value loss per distinct observation needs only the
            count, sum and sum of squares of its returns. Exact, and the networks run on the
            rollout's distinct observations only."""
            g = groups
            pos, neg, cnt, nv, sv, rr, n, nj = sums
            pos, neg, cnt, nv, sv = pos[k], neg[k], cnt[k], nv[k], sv[k]
            logp_all = torch.log_softmax(masked_logits(agent.actor(g.table)[g.obs_of], g.mask), 1)
            ratio = torch.exp(logp_all.gather(1, g.act[:, None]).squeeze(1) - g.logp_old)
            pg = -(pos * torch.clamp(ratio, max=1 + eps) + neg * torch.clamp(ratio, min=1 - eps)).sum() / n
            ent_g = -(logp_all.exp() * logp_all.masked_fill(~g.mask, 0.0)).sum(1)
            ent = (cnt * ent_g).sum() / n
            v = agent.critic(g.table).squeeze(1)
            v_loss = 0.5 * ((nv * v * v - 2 * v * sv).sum() + rr[k]) / nj
            with torch.no_grad():
                clip = (cnt * ((ratio - 1).abs() > eps).float()).sum() / n
                kl = (cnt * ((ratio - 1) - torch.log(ratio))).sum() / n
            return pg, ent, v_loss, clip, kl

        choice = mask.sum(1) > 1 if cfg.drop_forced else torch.ones(total, dtype=torch.bool)
        pi_idx = torch.nonzero(choice).squeeze(1)
        mb = common.minibatch_size(cfg, self.M)
        n_mb = max(1, total // mb)
        if len(pi_idx) < 2 * n_mb:  # (almost) no choice was made in this rollout: use every row
            pi_idx = torch.arange(total)
        pi_mb = len(pi_idx) // n_mb
        stats = {"pg_loss": 0.0, "v_loss": 0.0, "entropy": 0.0, "clipfrac": 0.0, "approx_kl": 0.0}
        count = 0
        for _ in range(cfg.n_epochs):
            perm = torch.randperm(total, generator=self.rng)
            pperm = pi_idx[torch.randperm(len(pi_idx), generator=self.rng)]
            rows_pi = pperm[: n_mb * pi_mb].view(n_mb, pi_mb)
            rows_v = perm[: n_mb * mb].view(n_mb, mb)
            sums = group_sums(rows_pi, rows_v) if cfg.dedup else None
            for k in range(n_mb):
                if sums is not None:
                    pg, ent, v_loss, clip, kl = group_losses(sums, k)
                else:
                    pg, ent, v_loss, clip, kl = row_losses(rows_pi[k], rows_v[k])
                loss = pg - cfg.ent_coef * ent + cfg.vf_coef * v_loss
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
                self.optim.step()
                for key, val in zip(stats, (pg, v_loss, ent, clip, kl), strict=True):
                    stats[key] += float(val.detach())
                count += 1
        self.updates += 1
        out = {k: v / max(count, 1) for k, v in stats.items()}
        out["forced_fraction"] = 1.0 - len(pi_idx) / total
        out["mean_reward"] = float(self.buf_rew.mean())
        return out

    def cycle(self, total_updates: int = 0) -> dict[str, float]:
        if self.cfg.anneal_lr and total_updates:
            frac = 1.0 - self.updates / total_updates
            for g in self.optim.param_groups:
                g["lr"] = frac * self.cfg.learning_rate
        self.collect()
        out = self.update()
        if self.episodes:
            v, s, r = (float(np.mean(col)) for col in zip(*self.episodes, strict=True))
            out.update({"episode/velocity": v, "episode/split_fraction": s, "episode/rounds": r})
            self.episodes = []
        out["agent_steps"] = float(self.agent_steps)
        self.history.append(out)
        if self.writer is not None and self.cfg.log_every and self.updates % self.cfg.log_every == 0:
            for k, v in out.items():
                self.writer.add_scalar(k if "/" in k else f"train/{k}", v, self.agent_steps)
        return out


def save(trainer: Trainer, cfg: Config, path: Path, report: dict[str, Any]) -> Path:
    """``path`` (.pt: actor state dict + meta JSON) and the meta beside it as .json."""
    import torch

    from ca_env.policies.torch_native import TORCH_ALGO, TORCH_FORMAT

    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": TORCH_FORMAT,
        "algo": TORCH_ALGO,
        "shield": cfg.shield,
        "env_id": cfg.env_id,
        "env_kwargs": env_kwargs(cfg),
        "train_config": dataclasses.asdict(cfg),
        "num_timesteps": trainer.agent_steps,
        "commit": common.git_commit(),
        "command": " ".join(sys.argv),
        "training": report,
    }
    text = json.dumps(meta, indent=2, sort_keys=True)
    actor = {k: v.detach().clone() for k, v in trainer.agent.actor.state_dict().items()}
    torch.save({"format": TORCH_FORMAT, "meta": text, "actor": actor}, path)
    path.with_suffix(".json").write_text(text + "\n", encoding="utf-8")
    return path


def main(cfg: Config) -> dict:
    import torch

    torch.set_num_threads(max(1, cfg.torch_threads))
    name = common.run_name(cfg)
    run_dir = Path(cfg.runs_dir) / name
    path = Path(cfg.save_path) if cfg.save_path else run_dir / "model.pt"
    writer = None
    if cfg.log_every:
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(run_dir))
        except ImportError:
            print("tensorboard not installed: no TensorBoard logs")
    trainer = Trainer(cfg, writer)
    per_cycle = cfg.n_steps * trainer.M
    total_updates = max(1, -(-cfg.total_timesteps // per_cycle))
    start = time.perf_counter()
    for u in range(total_updates):
        out = trainer.cycle(total_updates)
        if cfg.progress_bar and (u % 10 == 0 or u == total_updates - 1):
            vel = out.get("episode/velocity", float("nan"))
            print(
                f"update {u + 1}/{total_updates} steps {trainer.agent_steps} "
                f"sps {trainer.agent_steps / (time.perf_counter() - start):,.0f} "
                f"reward {out['mean_reward']:.4f} velocity {vel:.4f} entropy {out['entropy']:.3f}",
                flush=True,
            )
    wall = time.perf_counter() - start
    if writer is not None:
        writer.close()
    report: dict[str, Any] = {
        "train_wall_s": round(wall, 1),
        "agent_steps": trainer.agent_steps,
        "agent_steps_per_s": round(trainer.agent_steps / max(wall, 1e-9), 1),
        "curve": [
            {
                k: round(v, 6)
                for k, v in h.items()
                if k in ("agent_steps", "mean_reward", "episode/velocity", "episode/split_fraction")
            }
            for h in trainer.history
        ],
    }
    save(trainer, cfg, path, report)
    from ca_env.policies.torch_native import load_torch_policy

    policy = load_torch_policy(str(path))
    if cfg.obs_range == 1 and cfg.num_states == 1:
        from ca_env.policies.table import LookupTablePolicy

        table = LookupTablePolicy.from_policy(policy, name=path.stem)
        try:
            report["rules"] = str(
                table.save_rules(path.with_suffix(".rules"), comment=f"{path.name}: torch_ppo, tabulated")
            )
        except ValueError:
            report["rules"] = None  # the policy never moves
    if cfg.eval_rounds > 0:
        report["evaluation"] = common.evaluate(
            policy, cfg.shape, cfg.terrain, cfg.eval_batch, 0, cfg.eval_rounds
        )
    save(trainer, cfg, path, report)
    print(
        json.dumps({"checkpoint": str(path), **{k: v for k, v in report.items() if k != "curve"}}, indent=2)
    )
    return report


if __name__ == "__main__":
    main(common.parse_config(Config))
