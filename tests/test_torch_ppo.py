"""train/torch_ppo.py: the torch-native masked PPO over LatticeBatch arrays, and its .pt checkpoints."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ca_env.bench.protocol import evaluate  # noqa: E402
from ca_env.bench.suite import make_task  # noqa: E402
from ca_env.policies import make_policy  # noqa: E402
from ca_env.policies.checkpoint import CheckpointError  # noqa: E402
from ca_env.policies.learned import LearnedPolicy  # noqa: E402
from ca_env.policies.table import legal_masks_of, neighbourhood_space  # noqa: E402
from train import torch_ppo  # noqa: E402


def _cfg(tmp: Path, **kw) -> torch_ppo.Config:
    base = dict(shape="3x2", num_worlds=16, n_steps=16, n_epochs=2, total_timesteps=16 * 16 * 6 * 6,
                runs_dir=str(tmp), log_every=0, progress_bar=False, eval_rounds=0, max_cycles=64,
                torch_threads=1)  # fmt: skip
    base.update(kw)
    return torch_ppo.Config(**base)


def test_distinct_rows_round_trip():
    rng = np.random.default_rng(0)
    for width in (27, 75):  # one packed word, several
        obs = (rng.random((500, width)) < 0.1).astype(np.int8)
        obs[::2] = obs[0]
        first, inverse = torch_ppo.distinct(obs)
        assert np.array_equal(obs[first][inverse], obs)
        assert len(first) == len(np.unique(obs, axis=0))


def test_window_codes_are_the_cells_in_mixed_radix():
    """A window's code is its cell categories (free 0, obstacle 1, module in state s 2 + s) as
    digits: distinct windows, distinct codes; r=2 windows are too many to tabulate."""
    from ca_env.core.observe import one_hot

    rng = np.random.default_rng(1)
    for num_states in (1, 2):
        cats = rng.integers(0, 2 + num_states, size=(4000, 3, 3)).astype(np.uint8)
        obs = one_hot(cats, num_states).reshape(len(cats), -1)
        weights, size = torch_ppo.code_weights(one_hot(cats[:1], num_states).shape[1:])
        codes = np.empty(len(obs), dtype=np.int64)
        torch_ppo.window_codes(obs, weights, codes)
        radix = 2 + num_states
        assert size == radix**9
        assert np.array_equal(codes, cats.reshape(len(cats), -1).astype(np.int64) @ radix ** np.arange(9))
    assert torch_ppo.code_weights((3, 5, 5)) is None


def test_sampler_draws_the_masked_softmax():
    rng = np.random.default_rng(2)
    logits = rng.normal(size=(3, 9)).astype(np.float32)
    values = np.array([0.5, -1.0, 2.0], dtype=np.float32)
    m = 60000
    index = np.repeat(np.arange(3), m // 3)
    mask = np.zeros((m, 9), dtype=np.int8)
    mask[:, 0] = 1
    mask[index == 0, 3] = mask[index == 0, 7] = 1  # window 0: three legal actions
    mask[index == 1] = 1  # window 1: all nine; window 2: "stay" only (forced)
    act, bits = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64)
    logp, val = np.empty(m, dtype=np.float32), np.empty(m, dtype=np.float32)
    torch_ppo.sample_actions(index, mask, logits, values, rng.random(m), act, logp, val, bits)
    assert (mask[np.arange(m), act] == 1).all()
    assert np.array_equal(val, values[index])
    assert np.array_equal(bits, mask.astype(np.int64) @ (1 << np.arange(9)))
    for w in (0, 1):
        legal = mask[index == w][0] == 1
        p = np.where(legal, np.exp(logits[w] - logits[w][legal].max()), 0.0)
        p /= p.sum()
        freq = np.bincount(act[index == w], minlength=9) / (m // 3)
        assert np.abs(freq - p).max() < 0.015
        rows = index == w
        assert np.allclose(logp[rows], np.log(p[act[rows]]), atol=1e-5)
    assert (act[index == 2] == 0).all() and (logp[index == 2] == 0).all()


def _snapshot(tr):
    return (copy.deepcopy(tr.agent.state_dict()), copy.deepcopy(tr.optim.state_dict()),
            copy.deepcopy(tr.rng.bit_generator.state))  # fmt: skip


def _restore(tr, snap):
    tr.agent.load_state_dict(snap[0])
    tr.optim.load_state_dict(copy.deepcopy(snap[1]))  # it adopts the step tensors, not copies
    tr.rng.bit_generator.state = snap[2]


@pytest.mark.parametrize("obs_range, num_states", [(1, 1), (1, 2), (2, 1)])
def test_grouped_update_is_the_per_row_update(obs_range, num_states):
    """The update over grouped rows (window codes at r=1, distinct observations otherwise) moves
    the networks as the textbook per-row losses do, from the same rollout and minibatches."""
    tr = torch_ppo.Trainer(_cfg(Path("."), obs_range=obs_range, num_states=num_states, n_epochs=2))
    assert (tr.weights is not None) == (obs_range == 1)
    tr.cycle()
    tr.collect()
    snap = _snapshot(tr)
    results = []
    for dedup in (True, False):
        _restore(tr, snap)
        tr.cfg.dedup = dedup
        stats = tr.update()
        results.append(([p.detach().clone() for p in tr.agent.parameters()], stats))
    (grouped, s1), (rows, s2) = results
    for a, b in zip(grouped, rows, strict=True):
        assert torch.allclose(a, b, atol=2e-5)
    for key in ("pg_loss", "v_loss", "entropy", "clipfrac", "approx_kl"):
        assert s1[key] == pytest.approx(s2[key], rel=1e-3, abs=1e-6), key


def test_group_losses_equal_row_losses_and_their_gradients():
    tr = torch_ppo.Trainer(_cfg(Path("."), n_epochs=1))
    tr.cycle()  # a policy a little away from its initialisation
    tr.collect()
    batch = tr.batch()
    groups = torch_ppo.Groups(batch, tr.code_rows)
    assert groups.windows < len(batch.act) // 4  # few distinct windows: the point of grouping
    rng = np.random.default_rng(3)
    pi = np.flatnonzero((batch.bits & (batch.bits - 1)) != 0)
    rows_pi = pi[rng.permutation(len(pi))[: 4 * (len(pi) // 4)]].reshape(4, -1)
    rows_v = rng.permutation(len(batch.act)).reshape(4, -1)
    sums = groups.sums(batch, rows_pi, rows_v)
    for k in range(4):
        outs = []
        for losses in (torch_ppo.group_losses(tr.agent, groups, sums, k, 0.2),
                       torch_ppo.row_losses(tr.agent, batch, rows_pi[k], rows_v[k], 0.2)):  # fmt: skip
            tr.agent.zero_grad()
            pg, ent, v, clip, kl = losses
            (pg - 0.01 * ent + 0.5 * v).backward()
            outs.append(
                (
                    [float(x.detach()) if torch.is_tensor(x) else x for x in losses],
                    [p.grad.clone() for p in tr.agent.parameters()],
                )
            )
        (vals_g, grads_g), (vals_r, grads_r) = outs
        assert vals_g == pytest.approx(vals_r, rel=1e-4, abs=1e-6)
        for a, b in zip(grads_g, grads_r, strict=True):
            assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)


def test_short_run_learns_and_loads_as_policy(tmp_path):
    cfg = _cfg(tmp_path, save_path=str(tmp_path / "m.pt"), eval_rounds=0)
    tr = torch_ppo.Trainer(cfg)
    first = tr.cycle()
    for _ in range(5):
        last = tr.cycle()
    assert last["v_loss"] < first["v_loss"]  # the critic fits the returns
    assert all(np.isfinite(v) for v in last.values())
    path = torch_ppo.save(tr, cfg, tmp_path / "m.pt", {"agent_steps": tr.agent_steps})
    policy = make_policy(str(path))
    assert isinstance(policy, LearnedPolicy)
    # the numpy actor gives the trainer's own logits
    windows = neighbourhood_space()[:50]
    from ca_env.core.observe import one_hot

    obs = one_hot(windows, 1).reshape(50, -1).astype(np.float32)
    with torch.no_grad():
        want = tr.agent.actor(torch.from_numpy(obs)).numpy()
    assert np.allclose(policy.logits(windows), want, atol=1e-5)
    decision = policy.act(windows, legal_masks_of(windows), np.random.default_rng(0))
    assert (((legal_masks_of(windows) >> decision.moves) & 1) == 1).all()
    task = make_task("t", "ca_env/Locomotion-v0", "3x2", "flat", 30, None, "test")
    ev = evaluate(policy, task, 0)
    assert ev.metrics.rounds == 30


def test_two_state_policy_runs(tmp_path):
    cfg = _cfg(tmp_path, num_states=2, total_timesteps=16 * 16 * 6)
    tr = torch_ppo.Trainer(cfg)
    assert tr.n_actions == 18
    tr.cycle()
    path = torch_ppo.save(tr, cfg, tmp_path / "s.pt", {})
    policy = make_policy(str(path))
    assert policy.num_states == 2
    task = make_task("t", "ca_env/Locomotion-v0", "3x2", "flat", 10, None, "test")
    assert evaluate(policy, task, 0).metrics.rounds == 10


def test_bad_checkpoints_refused(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        make_policy(str(bad))

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "ca_env-torch-v1", "meta": "{}", "actor": Evil()}, evil)
    with pytest.raises(CheckpointError):
        make_policy(str(evil))
