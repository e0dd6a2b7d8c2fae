"""Issue 12: a checkpoint is untrusted input. Loading one runs none of its pickles, reads none of
its members unbounded, and a plain SB3 zip loads with the env settings given beside it."""

from __future__ import annotations

import base64
import io
import json
import math
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("sb3_contrib")

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "baselines" / "learned" / "mppo-sync-shield-r1.zip"

from ca_env.policies import make_policy  # noqa: E402
from ca_env.policies.checkpoint import CONFIG_MEMBER, MAX_JSON_BYTES, CheckpointError  # noqa: E402
from ca_env.policies.learned import LearnedPolicy  # noqa: E402
from ca_env.policies.table import neighbourhood_space  # noqa: E402


class _Payload:
    """Unpickling this creates the file ``marker`` (what a real payload would do worse)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _rewrite(src: Path, dst: Path, members: dict[str, bytes | None]) -> Path:
    """A copy of the zip ``src`` with some members replaced (None drops one)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for name in zin.namelist():
            if name in members:
                if members[name] is not None:
                    zout.writestr(name, members[name])
            else:
                zout.writestr(name, zin.read(name))
        for name, data in members.items():
            if name not in zin.namelist() and data is not None:
                zout.writestr(name, data)
    return dst


def _poisoned(tmp_path: Path, field: str) -> tuple[Path, Path]:
    """The shipped checkpoint with ``field`` of its ``data`` JSON a pickle that creates a file."""
    import pickle

    marker = tmp_path / f"ran-{field}"
    data = json.loads(zipfile.ZipFile(SHIPPED).read("data"))
    data[field][":serialized:"] = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    path = _rewrite(SHIPPED, tmp_path / f"poisoned-{field}.zip", {"data": json.dumps(data).encode()})
    return path, marker


@pytest.fixture(scope="module")
def windows() -> np.ndarray:
    return neighbourhood_space()


@pytest.fixture(scope="module")
def shipped_logits(windows) -> np.ndarray:
    return make_policy(str(SHIPPED)).logits(windows)


@pytest.mark.parametrize("field", ["observation_space", "lr_schedule", "policy_class"])
def test_planted_pickles_never_run(tmp_path: Path, field: str, windows, shipped_logits) -> None:
    path, marker = _poisoned(tmp_path, field)
    policy = make_policy(str(path))
    assert not marker.exists()
    assert np.array_equal(policy.logits(windows), shipped_logits)  # same network, same actions
    assert not marker.exists()


def test_the_planted_pickle_is_live_under_sb3s_own_load(tmp_path: Path) -> None:
    """What loading did before: SB3 unpickles ``data`` first, so the payload runs."""
    from sb3_contrib import MaskablePPO

    path, marker = _poisoned(tmp_path, "lr_schedule")
    try:
        MaskablePPO.load(path, device="cpu")
    except Exception:  # the payload returns a file object where a schedule belongs
        pass
    assert marker.exists()


def test_pickled_code_in_the_weights_is_refused(tmp_path: Path) -> None:
    import torch

    marker = tmp_path / "ran-weights"
    buffer = io.BytesIO()
    torch.save({"action_net.weight": _Payload(marker)}, buffer)
    path = _rewrite(SHIPPED, tmp_path / "weights.zip", {"policy.pth": buffer.getvalue()})
    with pytest.raises(CheckpointError, match=r"weights\.zip: policy\.pth is not plain weights"):
        make_policy(str(path))
    assert not marker.exists()


def test_a_config_member_inflating_past_the_cap_is_refused_unread(tmp_path: Path) -> None:
    bomb = b" " * (MAX_JSON_BYTES + 1)  # deflates to about 65 KB
    path = _rewrite(SHIPPED, tmp_path / "bomb.zip", {CONFIG_MEMBER: bomb})
    assert path.stat().st_size < 1_000_000
    with pytest.raises(CheckpointError, match=r"bomb\.zip: member 'ca_env.json' inflates to \d+ bytes"):
        make_policy(str(path))


@pytest.mark.parametrize(
    ("meta", "fragment"),
    [
        ([1, 2], "ca_env.json must be a JSON object, got list"),
        ("{", "is not JSON"),
        ({"stay_margin": math.nan}, "stay_margin must be a finite number, got nan"),
        ({"stay_margin": math.inf}, "stay_margin must be a finite number"),
        ({"stay_margin": True}, "stay_margin must be a finite number"),
        ({"shield": ["local"]}, "unknown shield"),
        ({"algo": ["ppo"]}, "unknown algorithm"),
    ],
)
def test_malformed_config_is_one_clear_error(tmp_path: Path, meta, fragment: str) -> None:
    if isinstance(meta, dict):
        base = json.loads(zipfile.ZipFile(SHIPPED).read(CONFIG_MEMBER))
        text = json.dumps({**base, **meta})
    else:
        text = meta if isinstance(meta, str) else json.dumps(meta)
    path = _rewrite(SHIPPED, tmp_path / "bad.zip", {CONFIG_MEMBER: text.encode()})
    with pytest.raises(CheckpointError, match=r"bad\.zip") as info:
        make_policy(str(path))
    assert fragment in str(info.value)


# ----------------------------------------------------------------------------- plain SB3 zips
def _plain_model(algo: str):
    import gymnasium as gym

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(0, 1, (27,), dtype=np.int8)
        action_space = gym.spaces.Discrete(9)

        def reset(self, seed=None, options=None):
            return np.zeros(27, dtype=np.int8), {}

        def step(self, action):
            return np.zeros(27, dtype=np.int8), 0.0, True, False, {}

        def action_masks(self):
            return np.ones(9, dtype=bool)

    import torch

    if algo == "ppo":
        from stable_baselines3 import PPO as Algo
    else:
        from sb3_contrib import MaskablePPO as Algo
    kwargs = {"net_arch": [32, 16], "activation_fn": torch.nn.ReLU}
    return Algo("MlpPolicy", Dummy(), n_steps=8, batch_size=8, device="cpu", policy_kwargs=kwargs)


@pytest.mark.parametrize("algo", ["ppo", "maskable_ppo"])
def test_plain_sb3_zip_loads_with_its_settings_beside_it(tmp_path: Path, algo: str, windows) -> None:
    import torch

    from ca_env.core.observe import one_hot

    model = _plain_model(algo)
    path = tmp_path / "plain.zip"
    model.save(path)
    with pytest.raises(CheckpointError, match=r"plain\.zip: no ca_env\.json inside .* plain\.json beside it"):
        make_policy(str(path))
    (tmp_path / "plain.json").write_text(json.dumps({"env_kwargs": {"obs_range": 1}}), encoding="utf-8")
    policy = make_policy(str(path))
    assert isinstance(policy, LearnedPolicy) and policy.meta["algo"] == algo and policy.shield == "none"
    obs = torch.as_tensor(one_hot(windows, 1).reshape(len(windows), -1).astype(np.float32))
    with torch.no_grad():
        expected = model.policy.get_distribution(obs).distribution.logits.numpy()
    assert np.allclose(policy.logits(windows), expected, atol=1e-6)


def test_unsupported_policy_is_named(tmp_path: Path) -> None:
    data = json.loads(zipfile.ZipFile(SHIPPED).read("data"))
    data["policy_class"]["__module__"] = "my_lab.policies"
    path = _rewrite(SHIPPED, tmp_path / "custom.zip", {"data": json.dumps(data).encode()})
    with pytest.raises(
        CheckpointError, match=r"custom\.zip: policy class my_lab\.policies\.\w+ cannot be rebuilt"
    ):
        make_policy(str(path))


# ----------------------------------------------------------------------------- the report stage
def test_report_reruns_only_policies_whose_files_match_their_rows(tmp_path: Path, monkeypatch) -> None:
    from ca_env.bench import protocol, report

    kept = tmp_path / "kept.zip"
    kept.write_bytes(SHIPPED.read_bytes())
    swapped = tmp_path / "swapped.zip"
    swapped.write_bytes(SHIPPED.read_bytes())
    rows = [
        {"policy": "five", "policy_digest": protocol.policy_digest("five")},
        {"policy": str(kept), "policy_digest": protocol.policy_digest(str(kept))},
        {"policy": str(swapped), "policy_digest": protocol.policy_digest(str(swapped))},
        {"policy": str(tmp_path / "gone.zip"), "policy_digest": "0" * 16},
        {"policy": "eight", "policy_digest": "not-its-digest"},
    ]
    swapped.write_bytes(SHIPPED.read_bytes() + b"changed after the run")
    assert report.trusted_policies(rows) == {"five", str(kept)}
    from types import SimpleNamespace

    from ca_env.bench.suite import get_suite

    def entry(name: str, spec: str) -> SimpleNamespace:  # a board's policy entry, one runner
        return SimpleNamespace(policy=name, key=name, runners={"rules": spec})

    board = SimpleNamespace(
        policies=[entry("swapped", str(swapped)), entry("eight", "eight")], suite=get_suite("v0")
    )
    top = {"flat-3x2": ["swapped"], "bumps-h1": ["eight"]}
    monkeypatch.setattr(report, "top_policies", lambda board: top)

    def refuse(*args: object):
        raise AssertionError(f"loaded an untrusted policy {args}")

    monkeypatch.setattr(protocol, "resolve_policy", refuse)
    monkeypatch.setattr(report, "_render_gif", refuse)
    assert report.write_gifs(board, tmp_path, trusted=report.trusted_policies(rows)) == {}  # type: ignore[arg-type]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
