"""RLlib checkpoints as policies, read without running code from them (no Ray needed here; the
round trip against RLlib's own module is in tests/test_rllib.py)."""

from __future__ import annotations

import json
import os
import pickle
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from ca_env.core.local import neighbourhood_space
from ca_env.core.observe import one_hot
from ca_env.policies import make_policy
from ca_env.policies.checkpoint import RLLIB_MODULE_STATE, CheckpointError


def fake_checkpoint(tmp: Path, weights: object, meta: dict | None = None) -> Path:
    """A directory laid out as RLlib writes one, with the given pickled weights."""
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "rllib_checkpoint.json").write_text("{}")
    (tmp / "ca_env.json").write_text(
        json.dumps(meta or {"algo": "rllib_ppo", "env_kwargs": {"obs_range": 1}})
    )
    state = tmp / RLLIB_MODULE_STATE
    state.parent.mkdir(parents=True)
    state.write_bytes(pickle.dumps(weights))
    return tmp


def small_module(rng: np.random.Generator) -> OrderedDict:
    def layer(out: int, inp: int) -> tuple[np.ndarray, np.ndarray]:
        return rng.normal(size=(out, inp)).astype(np.float32), rng.normal(size=out).astype(np.float32)

    (w0, b0), (w1, b1), (wp, bp) = layer(8, 27), layer(8, 8), layer(9, 8)
    return OrderedDict(
        {
            "encoder.actor_encoder.net.mlp.0.weight": w0,
            "encoder.actor_encoder.net.mlp.0.bias": b0,
            "encoder.actor_encoder.net.mlp.2.weight": w1,
            "encoder.actor_encoder.net.mlp.2.bias": b1,
            "pi.net.mlp.0.weight": wp,
            "pi.net.mlp.0.bias": bp,
            "vf.net.mlp.0.weight": np.zeros((1, 8), np.float32),
        }
    )


def test_the_actor_is_the_mlp_rllib_builds(tmp_path: Path) -> None:
    weights = small_module(np.random.default_rng(0))
    policy = make_policy(str(fake_checkpoint(tmp_path, weights)))
    cats = neighbourhood_space()
    x = one_hot(cats, 1).reshape(len(cats), -1).astype(np.float64)
    w = {k: v.astype(np.float64) for k, v in weights.items()}
    h = np.tanh(x @ w["encoder.actor_encoder.net.mlp.0.weight"].T + w["encoder.actor_encoder.net.mlp.0.bias"])
    h = np.tanh(h @ w["encoder.actor_encoder.net.mlp.2.weight"].T + w["encoder.actor_encoder.net.mlp.2.bias"])
    expected = h @ w["pi.net.mlp.0.weight"].T + w["pi.net.mlp.0.bias"]
    np.testing.assert_allclose(policy.logits(cats), expected)
    assert policy.radius == 1 and policy.name == tmp_path.name


class Payload:
    """Unpickling this would create a file: the test asserts it never appears."""

    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_planted_pickle_in_the_weights_never_runs(tmp_path: Path) -> None:
    target = tmp_path / "pwned"
    ckpt = fake_checkpoint(tmp_path / "ckpt", {"pi.net.mlp.0.weight": Payload(target)})
    with pytest.raises(CheckpointError, match="refused global"):
        make_policy(str(ckpt))
    assert not target.exists()


@pytest.mark.parametrize(
    ("weights", "meta", "message"),
    [
        ({"pi.net.mlp.0.weight": [1, 2]}, None, "refused global|not a dict of named arrays"),
        ({}, None, "no policy head"),
        (None, {"algo": "ppo", "env_kwargs": {"obs_range": 1}}, "not an RLlib algorithm"),
        (None, {"algo": "rllib_ppo"}, "obs_range"),
        (None, {"algo": "rllib_ppo", "env_kwargs": {"obs_range": 2}}, "needs 75 -> 9"),
    ],
)
def test_bad_checkpoints_name_the_problem(tmp_path: Path, weights, meta, message) -> None:
    ckpt = fake_checkpoint(
        tmp_path, small_module(np.random.default_rng(1)) if weights is None else weights, meta
    )
    with pytest.raises(CheckpointError, match=message):
        make_policy(str(ckpt))
