"""Torch-native PPO with action masks over the batched env's arrays (cleanrl style, one file).

One policy is shared by every module of every world. The rollout reads
:class:`ca_env.envs.batched.LatticeBatch` directly: rewards (B, N), episode ends (B,),
observations (B, N, C, k, k) int8 and masks stay arrays; no per-slot Python, no list of info
dicts. Then GAE, the clipped PPO objective and an entropy bonus, minibatched.

An r=1 window takes one of 3^9 values (4^9 with a state bit), so the rollout runs no torch per
step: a window's exact code (its cells as mixed-radix digits) indexes tables of the actor's
logits and the critic's values, filled once per rollout (for the windows the last one used, and
on first sight for others), and one numba kernel samples every module's masked action from
them. The update runs the networks once per gradient step on the rollout's distinct windows
(a few hundred) and sums the losses per (window, mask, action) group: exact, tested against the
textbook per-row losses (``--no-dedup``). Wider windows (r >= 2) run the networks on each step's
distinct observations.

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

import numba as nb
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


#: the largest window code space tabulated densely (r=1: 3^9 windows stateless, 4^9 with a state bit)
MAX_CODES = 1 << 20


def code_weights(obs_shape: tuple[int, ...]) -> tuple[np.ndarray, int] | None:
    """(w, size): ``obs_row @ w`` is the window's exact code in [0, size), a mixed-radix number
    over its cells (free 0, obstacle 1, module in state s 2 + s); None when size > MAX_CODES."""
    from ca_env.core.observe import BASE_CHANNELS, CH_MODULE, CH_OBSTACLE

    channels, cells = obs_shape[0], int(np.prod(obs_shape[1:]))
    nbits = channels - BASE_CHANNELS
    radix = 2 + (1 << nbits)
    if radix**cells > MAX_CODES:
        return None
    place = radix ** np.arange(cells, dtype=np.int64)
    w = np.zeros((channels, cells), dtype=np.int64)
    w[CH_OBSTACLE] = place
    w[CH_MODULE] = 2 * place
    for j in range(nbits):
        w[BASE_CHANNELS + j] = (1 << j) * place
    return w.reshape(-1), int(radix**cells)


@nb.njit(cache=True)
def window_codes(obs, weights, out):  # pragma: no cover - numba
    """``out[i] = obs[i] @ weights`` for (M, D) int8 rows."""
    for i in range(obs.shape[0]):
        c = 0
        for j in range(obs.shape[1]):
            c += obs[i, j] * weights[j]
        out[i] = c


@nb.njit(cache=True)
def sample_actions(index, mask, logits, values, u, act, logp, val, bits):  # pragma: no cover - numba
    """Row i samples from softmax(``logits[index[i]]``) over its legal actions (``mask[i]``) by
    the inverse CDF at ``u[i]``; writes the action, its log-probability, ``values[index[i]]`` and
    the mask as bits. A row with one legal action takes it with log-probability 0."""
    n_act = mask.shape[1]
    for i in range(mask.shape[0]):
        c = index[i]
        top, n, last, b = -np.inf, 0, 0, 0
        for a in range(n_act):
            if mask[i, a]:
                n += 1
                last = a
                b |= 1 << a
                if logits[c, a] > top:
                    top = logits[c, a]
        bits[i] = b
        val[i] = values[c]
        if n <= 1:
            act[i] = last
            logp[i] = 0.0
            continue
        total = 0.0
        for a in range(n_act):
            if mask[i, a]:
                total += np.exp(np.float64(logits[c, a]) - top)
        target, acc, chosen = u[i] * total, 0.0, last
        for a in range(n_act):
            if mask[i, a]:
                acc += np.exp(np.float64(logits[c, a]) - top)
                if acc > target:
                    chosen = a
                    break
        act[i] = chosen
        logp[i] = np.float64(logits[c, chosen]) - top - np.log(total)


def masked_logits(logits, mask):
    import torch

    return logits.masked_fill(~mask, -torch.inf)


def dense_inverse(key: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(one row per distinct key, inverse: row -> its distinct key, in key order) of int keys in
    [0, size), by a pass over a dense table instead of a sort."""
    remap = np.zeros(size, dtype=np.int64)
    remap[key] = 1
    uniq = np.flatnonzero(remap)
    remap[uniq] = np.arange(len(uniq))
    inverse = remap[key]
    rep = np.empty(len(uniq), dtype=np.int64)
    rep[inverse] = np.arange(len(key))
    return rep, inverse


def small_inverse(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dense_inverse` when the keys are small enough for a dense table, else a sort."""
    size = int(key.max()) + 1 if len(key) else 1
    if size <= 4 * len(key) + (1 << 16):
        return dense_inverse(key, size)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


@dataclass
class Batch:
    """A rollout flattened to rows (R = n_steps * modules): numpy arrays; ``codes`` is None
    when windows have no dense code (r >= 2)."""

    obs: np.ndarray  # (R, D) int8
    codes: np.ndarray | None  # (R,) int64
    mask: np.ndarray  # (R, A) bool
    bits: np.ndarray  # (R,) int64, the mask as bits
    act: np.ndarray  # (R,) int64
    logp_old: np.ndarray  # (R,) float32
    adv: np.ndarray  # (R,) float32
    ret: np.ndarray  # (R,) float32


class Groups:
    """A rollout's rows grouped once: distinct windows (``table``, float32, the networks' only
    input) and distinct (window, mask, action) triples, with each row's index into both. Rows of
    one triple share logits, the old log-probability (same policy, same window) and so the ratio."""

    def __init__(self, batch: Batch, code_rows: np.ndarray | None = None) -> None:
        import torch

        if batch.codes is not None and code_rows is not None:
            first, self.row_obs = small_inverse(batch.codes)
            rows = code_rows[batch.codes[first]]
        else:
            first, self.row_obs = distinct(batch.obs)
            rows = batch.obs[first]
        self.windows = len(first)
        self.table = torch.from_numpy(rows).float()
        n_act = batch.mask.shape[1]
        mfirst, mask_id = small_inverse(batch.bits)
        key = (self.row_obs * len(mfirst) + mask_id) * n_act + batch.act
        gfirst, self.row_group = small_inverse(key)
        self.size = len(gfirst)
        self.obs_of = torch.from_numpy(self.row_obs[gfirst])
        self.mask = torch.from_numpy(batch.mask[gfirst])
        self.bias = torch.zeros(self.mask.shape).masked_fill_(~self.mask, -1e9)
        self.act = torch.from_numpy(batch.act[gfirst])
        self.logp_old = torch.from_numpy(batch.logp_old[gfirst])

    def sums(self, batch: Batch, rows_pi: np.ndarray, rows_v: np.ndarray) -> tuple:
        """For every minibatch of an epoch at once ((n_mb, rows) index arrays): per group the sums
        of the minibatch-normalised positive and negative advantages and the row count, per window
        the count and sum of the returns, per minibatch the sum of squared returns."""
        import torch

        n_mb, g, u = rows_pi.shape[0], self.size, self.windows
        a = batch.adv[rows_pi].astype(np.float64)
        a = (a - a.mean(1, keepdims=True)) / (a.std(1, ddof=1, keepdims=True) + 1e-8)
        key = (np.arange(n_mb)[:, None] * g + self.row_group[rows_pi]).reshape(-1)
        pos = np.bincount(key, np.maximum(a, 0.0).reshape(-1), n_mb * g)
        neg = np.bincount(key, np.minimum(a, 0.0).reshape(-1), n_mb * g)
        cnt = np.bincount(key, minlength=n_mb * g)
        vkey = (np.arange(n_mb)[:, None] * u + self.row_obs[rows_v]).reshape(-1)
        r = batch.ret[rows_v].astype(np.float64)
        nv = np.bincount(vkey, minlength=n_mb * u)
        sv = np.bincount(vkey, r.reshape(-1), n_mb * u)

        def t(x: np.ndarray, width: int):
            return torch.from_numpy(x.astype(np.float32).reshape(n_mb, width))

        return (t(pos, g), t(neg, g), t(cnt, g), t(nv, u), t(sv, u), (r * r).sum(1),
                rows_pi.shape[1], rows_v.shape[1])  # fmt: skip


def row_losses(agent, batch: Batch, i: np.ndarray, j: np.ndarray, eps: float):
    """The textbook per-row losses of one minibatch (policy rows ``i``, value rows ``j``):
    (clipped policy loss, entropy, value loss) tensors, (clip fraction, approximate KL) floats."""
    import torch

    obs, mask = torch.from_numpy(batch.obs[i]).float(), torch.from_numpy(batch.mask[i])
    act = torch.from_numpy(batch.act[i])
    logp_all = torch.log_softmax(masked_logits(agent.actor(obs), mask), 1)
    ratio = torch.exp(logp_all.gather(1, act[:, None]).squeeze(1) - torch.from_numpy(batch.logp_old[i]))
    a = torch.from_numpy(batch.adv[i])
    a = (a - a.mean()) / (a.std() + 1e-8)
    pg = torch.max(-a * ratio, -a * ratio.clamp(1 - eps, 1 + eps)).mean()
    ent = -(logp_all.exp() * logp_all.masked_fill(~mask, 0.0)).sum(1).mean()
    v = agent.critic(torch.from_numpy(batch.obs[j]).float()).squeeze(1)
    v_loss = 0.5 * ((v - torch.from_numpy(batch.ret[j])) ** 2).mean()
    r = ratio.detach().numpy().astype(np.float64)
    return pg, ent, v_loss, float(np.mean(np.abs(r - 1) > eps)), float(np.mean((r - 1) - np.log(r)))


def group_losses(agent, g: Groups, sums: tuple, k: int, eps: float):
    """:func:`row_losses` of minibatch ``k``, summed per group: the clipped objective of a group
    is its positive advantages times min(r, 1+eps) plus its negative ones times max(r, 1-eps)
    (for a fixed sign, min(rA, clip(r)A) is linear in A), and the value loss of a window needs
    only the count, sum and sum of squares of its returns. Exact, and the networks run on the
    rollout's distinct windows only."""
    import torch

    pos, neg, cnt, nv, sv, rr, n, nj = sums
    pos, neg, cnt, nv, sv = pos[k], neg[k], cnt[k], nv[k], sv[k]
    # illegal logits at -1e9, not -inf: exp gives exactly 0 there and p * log p stays 0, not nan
    logp_all = torch.log_softmax(agent.actor(g.table)[g.obs_of] + g.bias, 1)
    ratio = torch.exp(logp_all.gather(1, g.act[:, None]).squeeze(1) - g.logp_old)
    pg = -(pos * torch.clamp(ratio, max=1 + eps) + neg * torch.clamp(ratio, min=1 - eps)).sum() / n
    ent = -(cnt[:, None] * logp_all.exp() * logp_all).sum() / n
    v = agent.critic(g.table).squeeze(1)
    v_loss = 0.5 * ((nv * v * v - 2 * v * sv).sum() + float(rr[k])) / nj
    r, c = ratio.detach().numpy().astype(np.float64), cnt.numpy()
    clip = float(c @ (np.abs(r - 1) > eps)) / n
    kl = float(c @ ((r - 1) - np.log(r))) / n
    return pg, ent, v_loss, clip, kl


class Trainer:
    """The rollout buffer, the env and the agent; :meth:`cycle` is one rollout + one update.

    The rollout runs no torch per step: with r=1 windows (a dense code space) the actor's logits
    and the critic's values are tabulated per window code, once per rollout for the windows the
    last one used and on first sight for new ones, and each step is a code computation and one
    sampling kernel over the env's arrays. Otherwise the networks run once per step on the
    step's distinct windows (``--dedup``) or on every row.
    """

    def __init__(self, cfg: Config, writer: Any = None) -> None:
        import torch

        self.cfg, self.writer = cfg, writer
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.lat, self.max_cycles = make_lattice(cfg)
        self.lat.reset(cfg.seed)
        b, n = self.lat.batch, self.lat.shape.modules
        self.B, self.N, self.M = b, n, b * n
        obs, mask, self.legal = self.lat.observe()
        self.obs_size = int(np.prod(obs.shape[2:]))
        self.n_actions = mask.shape[2]
        self.agent = build_agent(self.obs_size, self.n_actions, common.net_arch(cfg), cfg.stay_bias)
        self.optim = torch.optim.Adam(self.agent.parameters(), lr=cfg.learning_rate, eps=1e-5, fused=True)
        coded = code_weights(obs.shape[2:]) if cfg.dedup else None
        self.weights = None if coded is None else coded[0]
        if coded is not None:  # per window code: its observation row, logits and value
            size = coded[1]
            self.code_rows = np.zeros((size, self.obs_size), dtype=np.int8)
            self.logit_table = np.zeros((size, self.n_actions), dtype=np.float32)
            self.value_table = np.zeros(size, dtype=np.float32)
            self.known = np.zeros(size, dtype=bool)
            self.working = np.zeros(0, dtype=np.int64)  # the codes the last rollout used
        T, M = cfg.n_steps, self.M
        self.buf_obs = np.zeros((T, M, self.obs_size), dtype=np.int8)
        self.buf_code = np.zeros((T, M), dtype=np.int64)
        self.buf_mask = np.zeros((T, M, self.n_actions), dtype=bool)
        self.buf_bits = np.zeros((T, M), dtype=np.int64)
        self.buf_act = np.zeros((T, M), dtype=np.int64)
        self.buf_logp = np.zeros((T, M), dtype=np.float32)
        self.buf_val = np.zeros((T, M), dtype=np.float32)
        self.buf_rew = np.zeros((T, M), dtype=np.float32)
        self.buf_done = np.zeros((T, M), dtype=np.float32)  # 1: the episode ended after this step
        self.next_value = np.zeros(M, dtype=np.float32)
        self.obs, self.mask = obs.reshape(M, -1), mask.reshape(M, -1)
        self.agent_steps = 0
        self.updates = 0
        self.episodes: list[tuple[float, float, float]] = []  # (velocity, split, rounds) of ended worlds
        self.history: list[dict[str, float]] = []

    def _evaluate(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        with torch.no_grad():
            x = torch.from_numpy(rows).float()
            return self.agent.actor(x).numpy(), self.agent.critic(x).squeeze(1).numpy()

    def _tabulate(self, codes: np.ndarray, obs: np.ndarray) -> None:
        """Fill the tables for the codes not tabulated under the current networks."""
        fresh = ~self.known[codes]
        if fresh.any():
            idx = np.flatnonzero(fresh)
            new, first = np.unique(codes[idx], return_index=True)
            self.code_rows[new] = obs[idx[first]]
            self.logit_table[new], self.value_table[new] = self._evaluate(self.code_rows[new])
            self.known[new] = True

    def policy_rows(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(index (M,), logits (K, A), values (K,)): row i's logits are ``logits[index[i]]``."""
        if self.weights is not None:
            codes = np.empty(len(obs), dtype=np.int64)
            window_codes(obs, self.weights, codes)
            self._tabulate(codes, obs)
            return codes, self.logit_table, self.value_table
        if self.cfg.dedup:
            first, inverse = distinct(obs)
            return (inverse, *self._evaluate(obs[first]))
        return (np.arange(len(obs)), *self._evaluate(obs))

    def collect(self) -> None:
        cfg, lat = self.cfg, self.lat
        if self.weights is not None:  # the networks changed: tabulate the working set at once
            self.known[:] = False
            if len(self.working):
                rows = self.code_rows[self.working]
                self.logit_table[self.working], self.value_table[self.working] = self._evaluate(rows)
                self.known[self.working] = True
        for t in range(cfg.n_steps):
            index, logits, values = self.policy_rows(self.obs)
            self.buf_code[t] = index
            self.buf_obs[t] = self.obs
            self.buf_mask[t] = self.mask.view(np.bool_)
            u = self.rng.random(self.M)
            sample_actions(index, self.mask, logits, values, u, self.buf_act[t], self.buf_logp[t],
                           self.buf_val[t], self.buf_bits[t])  # fmt: skip
            actions = self.buf_act[t].reshape(self.B, self.N)
            obs, mask, self.legal, rewards, terminated, _ = lat.step(actions, self.legal)
            truncated = (lat.steps >= self.max_cycles) & ~terminated
            rew = rewards.reshape(-1).astype(np.float32)
            done = terminated | truncated
            if done.any():
                if truncated.any():  # bootstrap the cut-off tail from the last observation
                    rows = np.repeat(truncated, self.N)
                    index, _, values = self.policy_rows(obs.reshape(self.M, -1)[rows])
                    rew[rows] += np.float32(cfg.gamma) * values[index]
                for b in np.flatnonzero(done):  # finished worlds only
                    m = lat.metrics(int(b))
                    self.episodes.append((m["velocity"], float(m["components"] > 1), m["round"]))
                lat.reset_worlds(done)
                obs, mask, self.legal = lat.observe()
            self.buf_rew[t] = rew
            self.buf_done[t] = np.repeat(done, self.N)
            self.obs, self.mask = obs.reshape(self.M, -1), mask.reshape(self.M, -1)
        index, _, values = self.policy_rows(self.obs)
        self.next_value = values[index]
        if self.weights is not None:
            self.working = np.flatnonzero(self.known)
        self.agent_steps += cfg.n_steps * self.M

    def advantages(self) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.cfg
        adv = np.zeros_like(self.buf_rew)
        last = np.zeros(self.M, dtype=np.float32)
        for t in reversed(range(cfg.n_steps)):
            nxt = self.next_value if t == cfg.n_steps - 1 else self.buf_val[t + 1]
            live = 1.0 - self.buf_done[t]
            delta = self.buf_rew[t] + cfg.gamma * nxt * live - self.buf_val[t]
            last = delta + cfg.gamma * cfg.gae_lambda * live * last
            adv[t] = last
        return adv, adv + self.buf_val

    def batch(self) -> Batch:
        """The last rollout as rows, with its advantages and returns."""
        adv, ret = self.advantages()
        rows = self.cfg.n_steps * self.M
        return Batch(
            obs=self.buf_obs.reshape(rows, -1),
            codes=self.buf_code.reshape(rows) if self.weights is not None else None,
            mask=self.buf_mask.reshape(rows, -1),
            bits=self.buf_bits.reshape(rows),
            act=self.buf_act.reshape(rows),
            logp_old=self.buf_logp.reshape(rows),
            adv=adv.reshape(rows),
            ret=ret.reshape(rows),
        )

    def update(self) -> dict[str, float]:
        import torch

        cfg, agent = self.cfg, self.agent
        batch = self.batch()
        total = len(batch.act)
        eps = cfg.clip_range
        groups = Groups(batch, self.code_rows if self.weights is not None else None) if cfg.dedup else None
        bits = batch.bits
        choice = (bits & (bits - 1)) != 0 if cfg.drop_forced else np.ones(total, dtype=bool)
        pi_idx = np.flatnonzero(choice)
        mb = common.minibatch_size(cfg, self.M)
        n_mb = max(1, total // mb)
        if len(pi_idx) < 2 * n_mb:  # (almost) no choice was made in this rollout: use every row
            pi_idx = np.arange(total)
        pi_mb = len(pi_idx) // n_mb
        stats = {"pg_loss": 0.0, "v_loss": 0.0, "entropy": 0.0, "clipfrac": 0.0, "approx_kl": 0.0}
        count = 0
        for _ in range(cfg.n_epochs):
            rows_pi = pi_idx[self.rng.permutation(len(pi_idx))[: n_mb * pi_mb]].reshape(n_mb, pi_mb)
            rows_v = self.rng.permutation(total)[: n_mb * mb].reshape(n_mb, mb)
            sums = groups.sums(batch, rows_pi, rows_v) if groups is not None else None
            for k in range(n_mb):
                if groups is not None and sums is not None:
                    pg, ent, v_loss, clip, kl = group_losses(agent, groups, sums, k, eps)
                else:
                    pg, ent, v_loss, clip, kl = row_losses(agent, batch, rows_pi[k], rows_v[k], eps)
                loss = pg - cfg.ent_coef * ent + cfg.vf_coef * v_loss
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm, foreach=True)
                self.optim.step()
                for key, val in zip(
                    stats,
                    (float(pg.detach()), float(v_loss.detach()), float(ent.detach()), clip, kl),
                    strict=True,
                ):
                    stats[key] += val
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
    critic = {k: v.detach().clone() for k, v in trainer.agent.critic.state_dict().items()}
    # critic and Adam state make the file resumable (--resume); policies read only the actor
    blob = {"format": TORCH_FORMAT, "meta": text, "actor": actor, "critic": critic}
    blob["optim"] = trainer.optim.state_dict()
    torch.save(blob, path)
    path.with_suffix(".json").write_text(text + "\n", encoding="utf-8")
    return path


def resume(trainer: Trainer, cfg: Config) -> None:
    """Continue from ``cfg.resume`` (a ``.pt`` this script wrote), read like a policy is: with
    ``weights_only=True`` after the bounded checks of
    :func:`ca_env.policies.torch_native.read_torch_blob` (no pickled code runs, no tensor larger
    than its file, no NaN). The actor always; the critic, the Adam state and the step count when
    the file has them (older files held the actor alone: the critic and Adam then start fresh,
    and a line says so). A missing or unusable file is an error, never a fresh start."""
    import torch

    from ca_env.policies.checkpoint import CheckpointError, check_policy_meta, read_json_text
    from ca_env.policies.torch_native import read_torch_blob

    path = Path(cfg.resume)
    if not path.is_file():
        raise CheckpointError(f"--resume {path}: no such checkpoint file")
    blob = read_torch_blob(path)
    text = blob.get("meta")
    meta = check_policy_meta(read_json_text(text if isinstance(text, str) else "", f"{path}: meta"), path)
    saved = meta["env_kwargs"]
    for key in ("obs_range", "num_states"):
        if saved.get(key, 1) != getattr(cfg, key):
            raise CheckpointError(
                f"{path}: trained with {key} {saved.get(key, 1)}, this run has {getattr(cfg, key)}"
            )

    def restore(module: Any, state: Any, what: str) -> None:
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise CheckpointError(f"{path}: '{what}' must be a dict of tensors")
        try:
            module.load_state_dict(state, strict=True)
        except (RuntimeError, ValueError) as err:
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise CheckpointError(
                f"{path}: its {what} does not fit a {cfg.net_arch} network ({first[:200]}); pass the "
                "--net-arch it was trained with"
            ) from None

    restore(trainer.agent.actor, blob.get("actor"), "actor")
    if "critic" not in blob or "optim" not in blob:
        print(f"{path}: holds the actor only; the critic and Adam start fresh", file=sys.stderr)
        return
    restore(trainer.agent.critic, blob["critic"], "critic")
    params = list(trainer.agent.parameters())
    try:
        for index, slot in blob["optim"]["state"].items():
            for name in ("exp_avg", "exp_avg_sq"):
                if tuple(slot[name].shape) != tuple(params[index].shape):
                    raise ValueError(f"state {index}.{name} has shape {tuple(slot[name].shape)}")
        trainer.optim.load_state_dict(blob["optim"])
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as err:
        raise CheckpointError(f"{path}: 'optim' is not this network's Adam state ({err})") from None
    for group in trainer.optim.param_groups:  # this run's step size, not the saved one
        group["lr"] = cfg.learning_rate
    steps = meta.get("num_timesteps", 0)
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
        raise CheckpointError(f"{path}: num_timesteps {steps!r} is not a step count")
    trainer.agent_steps = steps


def main(cfg: Config) -> dict:
    import torch

    if cfg.resume and not Path(cfg.resume).is_file():  # before any log folder or env exists
        from ca_env.policies.checkpoint import CheckpointError

        raise CheckpointError(f"--resume {cfg.resume}: no such checkpoint file")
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
    if cfg.resume:
        resume(trainer, cfg)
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
    common.cli(main, Config)
