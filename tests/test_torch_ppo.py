"""train/torch_ppo.py: the torch-native masked PPO over LatticeBatch arrays, and its .pt checkpoints."""

from __future__ import annotations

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


def test_dedup_is_exact():
    """Running the MLPs on distinct rows and gathering gives the same update as on every row."""
    results = []
    for dedup in (True, False):
        tr = torch_ppo.Trainer(_cfg(Path("."), dedup=dedup, n_epochs=1))
        tr.collect()
        tr.update()
        results.append([p.detach().clone() for p in tr.agent.parameters()])
    for a, b in zip(*results, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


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
