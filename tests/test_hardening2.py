"""Issue 24, hardening round two: every hostile input of the probe, generated here, small.

Each test makes its own tiny hostile file. Loads of hostile files run in a subprocess under an
address-space limit (``ulimit -v``, 4 GB) so that a regression fails the test instead of
eating the machine. No test asserts wall time: the interrupt tests use a cell that never ends,
so only the mechanism (killing the workers) can end the run.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import resource
import signal
import sqlite3
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ca_env.cli import main

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "baselines" / "learned" / "mppo-sync-shield-r1.zip"
#: the address space a subprocess that loads a hostile file may take
ADDRESS_SPACE = 4 * 1024**3
#: generous guard against a hang (a hang is a failure; the value is not a timing claim)
HANG_GUARD_S = 300


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE, ADDRESS_SPACE))


def _run(args: list[str], env: dict[str, str] | None = None, **kw) -> subprocess.CompletedProcess:  # noqa: ANN003
    """``args`` in a subprocess under the address-space limit, from the repo root."""
    return subprocess.run(
        args,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=HANG_GUARD_S,
        preexec_fn=_limited,
        env={**os.environ, "OMP_WAIT_POLICY": "passive", **(env or {})},
        **kw,
    )


LOAD = "import sys\nfrom ca_env.policies import make_policy\nmake_policy(sys.argv[1])\nprint('loaded')\n"


def _load(path: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return _run([sys.executable, "-c", LOAD, str(path)], env)


def _refused(result: subprocess.CompletedProcess, *fragments: str) -> str:
    """The one CheckpointError line of a refused load, checked for ``fragments``."""
    assert result.returncode != 0 and "loaded" not in result.stdout, result.stdout
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("ca_env.policies.checkpoint.CheckpointError: "), result.stderr[-2000:]
    for fragment in fragments:
        assert fragment in last, last
    return last


# ----------------------------------------------------------------------------- hostile files
torch = pytest.importorskip("torch")
pytest.importorskip("sb3_contrib")

from ca_env.policies.checkpoint import CheckpointError, json_depth, read_rllib_state  # noqa: E402
from ca_env.policies.torch_native import TORCH_ALGO, TORCH_FORMAT  # noqa: E402

META = {"format": "ca_env-learned-v1", "algo": TORCH_ALGO, "env_kwargs": {"obs_range": 1, "num_states": 1}}


def _actor(width: int = 8, bad: str = "") -> dict:
    """The layers of a torch-native actor 27 -> width -> 9; ``bad``: stride0 | nan."""
    if bad == "stride0":  # every layer a view of one number: 27 -> width -> width -> 9
        one = torch.zeros(1)
        return {"0.weight": one.expand(width, 27), "0.bias": one.expand(width),
                "2.weight": one.expand(width, width), "2.bias": one.expand(width),
                "4.weight": one.expand(9, width), "4.bias": one.expand(9)}  # fmt: skip
    w2 = torch.randn(9, width)
    if bad == "nan":
        w2[0, 0] = float("nan")
    return {
        "0.weight": torch.randn(width, 27),
        "0.bias": torch.zeros(width),
        "2.weight": w2,
        "2.bias": torch.zeros(9),
    }


def _pt(path: Path, actor: dict, meta: str | None = None) -> Path:
    torch.save(
        {"format": TORCH_FORMAT, "meta": json.dumps(META) if meta is None else meta, "actor": actor}, path
    )
    return path


def _rezip(src: bytes, compress: int = zipfile.ZIP_STORED, members: dict[str, bytes] | None = None) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(src)) as zin, zipfile.ZipFile(out, "w", compress) as zout:
        for info in zin.infolist():
            data = (members or {}).get(info.filename, zin.read(info))
            zout.writestr(info.filename, data, compress_type=compress)
    return out.getvalue()


def _sb3(tmp: Path, name: str, members: dict[str, bytes]) -> Path:
    path = tmp / name
    path.write_bytes(_rezip(SHIPPED.read_bytes(), zipfile.ZIP_DEFLATED, members))
    return path


def _policy_pth(state_change) -> bytes:  # noqa: ANN001
    state = torch.load(io.BytesIO(zipfile.ZipFile(SHIPPED).read("policy.pth")), weights_only=True)
    state_change(state)
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def test_stride_zero_pt_is_refused_before_it_allocates(tmp_path: Path) -> None:
    # 2 kB on disk, a 30000x30000 layer: 3.6 GB as float32 (7.2 GB as float64) once copied
    path = _pt(tmp_path / "b.pt", _actor(30000, bad="stride0"))
    assert path.stat().st_size < 10_000
    _refused(_load(path), "b.pt", "strides", "stride-0")
    r = _run([sys.executable, "-m", "ca_env.cli", "bench", "run", "--policy", str(path), "--tasks", "flat-3x2",
              "--db", str(tmp_path / "r.sqlite"), "--no-report", "--no-progress", "--workers", "1"])  # fmt: skip
    assert r.returncode == 2 and r.stderr.startswith("ca-env: error: ") and r.stderr.count("\n") == 1, (
        r.stderr
    )


def test_stride_zero_weights_in_an_sb3_zip_are_refused(tmp_path: Path) -> None:
    def expand(state: dict) -> None:
        state["mlp_extractor.policy_net.0.weight"] = torch.zeros(1).expand(64, 27)

    _refused(_load(_sb3(tmp_path, "s.zip", {"policy.pth": _policy_pth(expand)})), "policy.pth", "stride")


def test_nan_weights_are_refused_at_load(tmp_path: Path) -> None:
    _refused(_load(_pt(tmp_path / "n.pt", _actor(bad="nan"))), "NaN or infinite")

    def poison(state: dict) -> None:
        state["action_net.weight"][0, 0] = float("inf")

    _refused(_load(_sb3(tmp_path, "n.zip", {"policy.pth": _policy_pth(poison)})), "NaN or infinite")


def test_nan_weights_are_one_line_from_bench_run(tmp_path: Path) -> None:
    path = _pt(tmp_path / "n.pt", _actor(bad="nan"))
    args = ["bench", "run", "--policy", str(path), "--tasks", "flat-3x2", "--db", str(tmp_path / "r.sqlite")]
    r = _run([sys.executable, "-m", "ca_env.cli", *args, "--no-report", "--no-progress", "--workers", "1"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "NaN or infinite" in r.stderr, r.stderr


def test_deflated_records_are_refused_unread(tmp_path: Path) -> None:
    # 64 MB of zeros deflates to ~64 kB: a record torch would inflate past any file cap
    src = _pt(tmp_path / "plain.pt", {**_actor(), "0.weight": torch.zeros(4096, 4096)}).read_bytes()
    path = tmp_path / "d.pt"
    path.write_bytes(_rezip(src, zipfile.ZIP_DEFLATED))
    assert path.stat().st_size < 1_000_000
    _refused(_load(path), "is compressed")


def test_a_storage_larger_than_its_record_is_refused(tmp_path: Path) -> None:
    """The file declares more elements than its record holds: torch would hand out uninitialised
    memory as weights."""
    src = _pt(tmp_path / "plain.pt", _actor(64)).read_bytes()
    with zipfile.ZipFile(io.BytesIO(src)) as z:
        record = next(n for n in z.namelist() if "/data/" in n and z.getinfo(n).file_size == 64 * 27 * 4)
    path = tmp_path / "u.pt"
    path.write_bytes(_rezip(src, members={record: b"\0" * 16}))
    _refused(_load(path), "declares", "uninitialised")


def test_deep_meta_json_is_one_line(tmp_path: Path) -> None:
    deep = "[" * 200_000 + "]" * 200_000
    assert json_depth(deep.encode()) == 200_000
    assert json_depth(b'{"a": "[[[[", "b": [1, [2]]}') == 3  # brackets inside strings do not count
    _refused(_load(_pt(tmp_path / "j.pt", _actor(), meta=deep)), "nests 200000 levels deep")


def test_huge_text_description_is_refused_before_literal_eval(tmp_path: Path) -> None:
    data = json.loads(zipfile.ZipFile(SHIPPED).read("data"))
    data["observation_space"]["_shape"] = "[" + "1," * 2_500_000 + "]"  # 5 MB of list literal
    path = _sb3(tmp_path, "t.zip", {"data": json.dumps(data).encode()})
    assert path.stat().st_size < 200_000
    _refused(_load(path), "observation shape is described by 5000002 characters")


def test_the_memory_bound_governs_the_weights(tmp_path: Path) -> None:
    path = _pt(tmp_path / "w.pt", _actor(3000))  # 110k numbers: 1.8 MB as float64 copies
    assert "loaded" in _load(path).stdout
    _refused(_load(path, {"CA_ENV_MAX_BYTES": "1M"}), "over the memory bound")


class _Reduce:
    """Pickles as ``func(*args)`` then BUILD with ``state``: hostile numpy pickles by hand."""

    def __init__(self, func, args, state=None) -> None:  # noqa: ANN001
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):  # noqa: ANN204
        return (self.func, self.args, self.state) if self.state is not None else (self.func, self.args)


def _rllib_dir(tmp: Path, module_state: bytes, extra: dict[str, bytes] | None = None) -> Path:
    from ca_env.policies.checkpoint import RLLIB_MODULE_STATE

    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "rllib_checkpoint.json").write_text("{}")
    (tmp / "ca_env.json").write_text(json.dumps({"algo": "rllib_ppo", "env_kwargs": {"obs_range": 1}}))
    (tmp / RLLIB_MODULE_STATE).parent.mkdir(parents=True)
    (tmp / RLLIB_MODULE_STATE).write_bytes(module_state)
    for name, data in (extra or {}).items():
        (tmp / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp / name).write_bytes(data)
    return tmp


def _reconstruct():  # noqa: ANN202
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]
    return _reconstruct


def test_object_dtype_arrays_are_refused(tmp_path: Path) -> None:
    """~150 bytes, only admitted globals: an object array of 300M slots (2.4 GB of pointers)."""
    state = (1, (300_000_000,), np.dtype("O"), False, [])
    bomb = pickle.dumps({"pi.net.mlp.0.weight": _Reduce(_reconstruct(), (np.ndarray, (0,), b"b"), state)}, 4)
    assert len(bomb) < 300
    _refused(_load(_rllib_dir(tmp_path / "ck", bomb)), "refused", "dtype")


def test_an_array_whose_data_does_not_fit_its_shape_is_refused(tmp_path: Path) -> None:
    state = (1, (100_000, 100_000), np.dtype("float64"), False, b"\0" * 8)
    bomb = pickle.dumps({"pi.net.mlp.0.weight": _Reduce(_reconstruct(), (np.ndarray, (0,), b"b"), state)}, 4)
    _refused(_load(_rllib_dir(tmp_path / "ck", bomb)), "does not fit")


def test_build_on_a_dtype_is_one_line(tmp_path: Path) -> None:
    """numpy raised SystemError when BUILD gave a dtype a state it does not take."""
    state = (3, "|", None, (1,), {"a": (np.dtype("f8"), 0)}, 8, 1, 0)  # numpy: SystemError
    with pytest.raises(SystemError):
        np.dtype("V8").__setstate__(state)
    bomb = pickle.dumps({"pi.net.mlp.0.weight": _Reduce(np.dtype, ("V8", False, True), state)}, 4)
    _refused(_load(_rllib_dir(tmp_path / "ck", bomb)), "module_state.pkl", "refused dtype")


# ----------------------------------------------------------------------------- --resume
class _Payload:
    """Unpickling this creates the file ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):  # noqa: ANN204
        return (open, (self.marker, "w"))


def _poison_every_field(src: Path, dst: Path, tmp: Path) -> list[Path]:
    """``src`` with every pickled field of its ``data`` (and its pytorch variables) a payload."""
    data = json.loads(zipfile.ZipFile(src).read("data"))
    markers = []
    for key, value in data.items():
        if isinstance(value, dict) and ":serialized:" in value:
            markers.append(tmp / f"ran-{key}")
            value[":serialized:"] = base64.b64encode(pickle.dumps(_Payload(markers[-1]))).decode()
    members = {"data": json.dumps(data).encode()}
    buf = io.BytesIO()
    torch.save({"x": _Payload(tmp / "ran-variables")}, buf)
    members["pytorch_variables.pth"] = buf.getvalue()
    markers.append(tmp / "ran-variables")
    dst.write_bytes(_rezip(src.read_bytes(), zipfile.ZIP_DEFLATED, members))
    (dst.with_suffix(".json")).write_bytes(src.with_suffix(".json").read_bytes())
    return markers


SMALL_RUN = ["--shape", "3x2", "--num-worlds", "2", "--batch-size", "64", "--n-epochs", "1", "--eval-rounds", "0",
             "--no-progress-bar", "--total-timesteps", "64"]  # fmt: skip


@pytest.mark.parametrize("script", ["maskable_ppo", "curriculum"])
def test_resume_runs_no_payload(tmp_path: Path, script: str) -> None:
    evil = tmp_path / "evil.zip"
    markers = _poison_every_field(SHIPPED, evil, tmp_path)
    assert len(markers) >= 11
    extra = ["--stages", "3x2/flat/64", "--slots", "12"] if script == "curriculum" else []
    r = _run([sys.executable, f"train/{script}.py", "--resume", str(evil), *SMALL_RUN, *extra,
              "--save-path", str(tmp_path / "out.zip"), "--runs-dir", str(tmp_path / "runs")])  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert not [m.name for m in markers if m.exists()]
    meta = json.loads((tmp_path / "out.json").read_text())
    assert meta["num_timesteps"] > 5_000_000  # continued from the checkpoint's 5,017,600 steps


def test_resume_restores_the_weights_and_adam_state_sb3_load_would(tmp_path: Path) -> None:
    from sb3_contrib import MaskablePPO

    from train import common, maskable_ppo

    cfg = common.parse_config(maskable_ppo.Config, ["--resume", str(SHIPPED), *SMALL_RUN])
    env = common.make_env(cfg)
    try:
        ours = common.build_model(MaskablePPO, cfg, env, None)
        theirs = MaskablePPO.load(SHIPPED, env=env, device="cpu")  # the trusted shipped file only
        for (k, a), (_, b) in zip(
            ours.policy.state_dict().items(), theirs.policy.state_dict().items(), strict=True
        ):
            assert torch.equal(a, b), k
        so, st = ours.policy.optimizer.state_dict()["state"], theirs.policy.optimizer.state_dict()["state"]
        assert so.keys() == st.keys()
        for i in so:
            for name in ("exp_avg", "exp_avg_sq", "step"):
                assert torch.equal(so[i][name], st[i][name]), (i, name)
        assert ours.num_timesteps == theirs.num_timesteps == 5_017_600
    finally:
        env.close()


def test_plain_ppo_resume_refuses_a_maskable_checkpoint_in_one_line(tmp_path: Path) -> None:
    r = _run([sys.executable, "train/ppo.py", "--resume", str(SHIPPED), *SMALL_RUN])
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr[-2000:]
    assert r.stderr.startswith("ppo.py: error: ") and "maskable_ppo checkpoint" in r.stderr


@pytest.mark.parametrize("script", ["torch_ppo", "maskable_ppo"])
def test_a_missing_resume_file_is_an_error(tmp_path: Path, script: str) -> None:
    save = tmp_path / ("m.pt" if script == "torch_ppo" else "m.zip")
    r = _run([sys.executable, f"train/{script}.py", "--resume", str(tmp_path / "nonexistent.pt"), *SMALL_RUN,
              "--runs-dir", str(tmp_path / "runs"), "--save-path", str(save)])  # fmt: skip
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.count("\n") == 1 and "no such checkpoint file" in r.stderr, r.stderr
    assert not save.exists()  # no run from scratch


def test_torch_ppo_resume_restores_actor_critic_and_adam(tmp_path: Path) -> None:
    from train import common, torch_ppo

    argv = ["--shape", "3x2", "--num-worlds", "4", "--n-steps", "8", "--eval-rounds", "0"]
    cfg = common.parse_config(torch_ppo.Config, argv)
    first = torch_ppo.Trainer(cfg)
    first.cycle()
    path = torch_ppo.save(first, cfg, tmp_path / "m.pt", {})
    again_cfg = common.parse_config(torch_ppo.Config, [*argv, "--resume", str(path)])
    again = torch_ppo.Trainer(again_cfg)
    torch_ppo.resume(again, again_cfg)
    for a, b in zip(first.agent.state_dict().values(), again.agent.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    want, got = first.optim.state_dict()["state"], again.optim.state_dict()["state"]
    assert want.keys() == got.keys() and all(torch.equal(want[i]["exp_avg"], got[i]["exp_avg"]) for i in want)
    assert again.agent_steps == first.agent_steps > 0
    # a hostile .pt is refused by the policy loader's checks before anything is restored
    _pt(tmp_path / "b.pt", _actor(30000, bad="stride0"))
    bad_cfg = common.parse_config(torch_ppo.Config, [*argv, "--resume", str(tmp_path / "b.pt")])
    with pytest.raises(CheckpointError, match="stride"):
        torch_ppo.resume(torch_ppo.Trainer(bad_cfg), bad_cfg)


def test_rllib_resume_reads_every_state_file_with_the_numpy_unpickler(tmp_path: Path) -> None:
    from collections import OrderedDict

    from train import rllib_ppo

    rng = np.random.default_rng(0)
    weights = OrderedDict(
        {
            "encoder.actor_encoder.net.mlp.0.weight": rng.normal(size=(8, 27)).astype(np.float32),
            "encoder.actor_encoder.net.mlp.0.bias": np.zeros(8, np.float32),
            "pi.net.mlp.0.weight": rng.normal(size=(9, 8)).astype(np.float32),
            "pi.net.mlp.0.bias": np.zeros(9, np.float32),
        }
    )
    learner = {
        "optimizer": {"opt": {"state": {0: {"step": 3.0, "exp_avg": np.ones(4)}}}},
        "weights_seq_no": 2,
    }
    good = _rllib_dir(tmp_path / "good", pickle.dumps(weights),
                      {"learner_group/learner/state.pkl": pickle.dumps(learner),
                       "algorithm_state.pkl": pickle.dumps({"training_iteration": np.int64(4)})})  # fmt: skip
    state = read_rllib_state(good)
    assert state["training_iteration"] == 4
    assert state["learner_group"]["learner"]["weights_seq_no"] == 2
    assert np.array_equal(state["learner_group"]["learner"]["rl_module"]["shared"]["pi.net.mlp.0.weight"],
                          weights["pi.net.mlp.0.weight"])  # fmt: skip

    class Algo:
        given = None

        def set_state(self, st: dict) -> None:
            Algo.given = st

    rllib_ppo.resume(Algo(), rllib_ppo.Config(resume=str(good)))
    assert Algo.given is not None and "learner_group" in Algo.given
    marker = tmp_path / "ran"
    evil = _rllib_dir(tmp_path / "evil", pickle.dumps(weights),
                      {"learner_group/learner/state.pkl": pickle.dumps({"x": _Payload(marker)})})  # fmt: skip
    Algo.given = None
    with pytest.raises(CheckpointError, match="refused global"):
        rllib_ppo.resume(Algo(), rllib_ppo.Config(resume=str(evil)))
    assert not marker.exists() and Algo.given is None
    with pytest.raises(CheckpointError, match="no such checkpoint directory"):
        rllib_ppo.resume(Algo(), rllib_ppo.Config(resume=str(tmp_path / "nowhere")))


def test_the_shipped_scripts_never_trust_a_checkpoint() -> None:
    """No script or shipped command loads a checkpoint with SB3's or RLlib's unpickling loaders."""
    for path in [*(REPO / "train").glob("*.py"), *(REPO / "train" / "benchmark").glob("*.sh")]:
        text = path.read_text()
        for call in (".load(cfg.resume", "restore_from_path(", "trust-checkpoint", "weights_only=False"):
            assert call not in text, (path.name, call)


# ----------------------------------------------------------------------------- env, runtime, verifier
def test_env_agents_are_bounded_before_allocating() -> None:
    code = "import ca_env\nca_env.make('ca_env/Locomotion-v0', shape='3x2x100000')\nprint('made')"
    r = _run([sys.executable, "-c", code])
    assert r.returncode != 0 and "made" not in r.stdout
    assert "MemoryBoundError: the agents of a 3x2x100000 robot" in r.stderr.strip().splitlines()[-1]


def test_env_options_are_strict() -> None:
    import ca_env

    with pytest.raises(ValueError, match="terminate_on_split must be True or False, got 'no'"):
        ca_env.make("ca_env/Locomotion-v0", shape="3x2", terminate_on_split="no")
    with pytest.raises(ValueError, match="progress_weight must be at most"):
        ca_env.make("ca_env/Locomotion-v0", shape="3x2", progress_weight=1e308)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--loss", "-1"], "--loss is a probability in [0, 1]"),
        (["--loss", "2"], "--loss is a probability in [0, 1]"),
        (["--loss", "nan"], "--loss is a probability in [0, 1]"),
        (["--loss", "inf"], "--loss is a probability in [0, 1]"),
        (["--shape", "6x3", "--crash", "18"], "--crash must be in [0, 17]"),
        (["--crash", "-1"], "--crash must be in"),
        (["--shape", "100000x2"], "over the memory bound"),
        (["--time-unit", "0"], "--time-unit must be a positive number"),
    ],
)
def test_message_runtime_flags_are_validated(capsys: pytest.CaptureFixture[str], flags, message: str) -> None:  # noqa: ANN001
    assert main(["simulate", "--rules", "five", "--runtime", "messages", "--rounds", "2", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ca-env: error: ") and message in err and err.count("\n") == 1, err


def test_verifier_default_bound_is_the_documented_one(monkeypatch: pytest.MonkeyPatch) -> None:
    from ca_env.core.limits import DEFAULT_MAX_BYTES
    from ca_env.verify import default_max_states
    from ca_env.verify.explore import _BYTES_PER_STATE_BUDGET

    monkeypatch.delenv("CA_ENV_MAX_BYTES", raising=False)
    assert default_max_states() == DEFAULT_MAX_BYTES // _BYTES_PER_STATE_BUDGET


# ----------------------------------------------------------------------------- the database is data
from ca_env.bench.runner import run_suite  # noqa: E402
from ca_env.bench.store import ResultStore  # noqa: E402
from ca_env.bench.suite import get_suite  # noqa: E402

V0 = get_suite("v0")


def _db(path: Path) -> Path:
    with ResultStore(path) as store:
        run_suite(V0, store, ["stay"], ("flat-3x2",), workers=1, progress=False)
    return path


def _copy_rows_as(db: Path, policy: str, digest: str | None = None) -> None:
    """Add a copy of the stored rows under another policy spec (column-agnostic)."""
    con = sqlite3.connect(db)
    con.execute("CREATE TEMP TABLE t AS SELECT * FROM results")
    con.execute("UPDATE t SET policy = ?", (policy,))
    if digest is not None:
        con.execute("UPDATE t SET policy_digest = ?", (digest,))
    con.execute("INSERT INTO results SELECT * FROM t")
    con.commit()
    con.close()


@pytest.mark.parametrize(
    ("sql", "kind"),
    [
        (
            "CREATE TRIGGER t AFTER INSERT ON results BEGIN DELETE FROM results WHERE policy = 'five'; END",
            "trigger 't'",
        ),
        ("CREATE VIEW v AS SELECT * FROM results", "view 'v'"),
        ("CREATE TABLE extra (x)", "table 'extra'"),
        ("CREATE INDEX i ON results (velocity)", "index 'i'"),
    ],  # fmt: skip
    ids=["trigger", "view", "table", "index"],
)
def test_objects_the_store_did_not_create_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], sql: str, kind: str
) -> None:
    db = _db(tmp_path / "r.sqlite")
    con = sqlite3.connect(db)
    con.execute(sql)
    con.commit()
    con.close()
    before = db.read_bytes()
    for argv in (["run", "--policy", "five", "--tasks", "flat-3x2", "--no-report", "--no-progress"], ["show"],
                 ["report", "--no-gifs", "--out", str(tmp_path / "b")], ["claims"]):  # fmt: skip
        assert main(["bench", *argv, "--suite", "v0", "--db", str(db)] if argv[0] != "claims"
                    else ["bench", "claims", "--db", str(db)]) == 2, argv  # fmt: skip
        err = capsys.readouterr().err
        assert err.startswith("ca-env: error: ") and kind in err and err.count("\n") == 1, err
    assert db.read_bytes() == before


def test_a_fifo_as_db_is_refused(tmp_path: Path) -> None:
    fifo = tmp_path / "r.sqlite"
    os.mkfifo(fifo)
    for sub in ("show", "run"):
        r = _run([sys.executable, "-m", "ca_env.cli", "bench", sub, "--db", str(fifo)])
        assert r.returncode == 2 and "not a regular file" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_show_never_loads_a_policy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:  # noqa: ANN001
    import ca_env.policies.learned as learned
    import ca_env.policies.registry as registry

    db = _db(tmp_path / "r.sqlite")
    ck = _rllib_dir(tmp_path / "ck", pickle.dumps({}))  # an RLlib directory named by a row
    _copy_rows_as(db, str(ck))

    def refuse(*args: object, **kw: object) -> None:
        raise AssertionError(f"bench show loaded a policy {args}")

    monkeypatch.setattr(learned.LearnedPolicy, "load_rllib", refuse)
    monkeypatch.setattr(registry, "make_policy", refuse)
    assert main(["bench", "show", "--suite", "v0", "--db", str(db)]) == 0
    assert "ck" in capsys.readouterr().out


def test_report_reruns_only_the_policies_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ca_env.bench import report
    from ca_env.bench.protocol import policy_digest

    db = _db(tmp_path / "r.sqlite")
    bomb = _pt(tmp_path / "b.pt", _actor(30000, bad="stride0"))
    _copy_rows_as(db, str(bomb), policy_digest(str(bomb)))  # the digest matches the file beside it
    rendered: list[list[str]] = []
    monkeypatch.setattr(report, "_render_gif", lambda v, n, specs, *a: rendered.append(list(specs)))
    out = tmp_path / "board"
    assert (
        main(["bench", "report", "--suite", "v0", "--db", str(db), "--out", str(out), "--workers", "1"]) == 0
    )
    assert not any(str(bomb) in specs for specs in rendered)  # a GIF needing it is left out
    rendered.clear()
    (out / "gifs" / "index.json").unlink()
    argv = ["bench", "report", "--suite", "v0", "--db", str(db), "--out", str(out), "--workers", "1"]
    assert main([*argv, "--policy", str(bomb)]) == 0
    assert any(str(bomb) in specs for specs in rendered)


def test_impossible_and_foreign_claims_are_reported_and_cleared(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    db = _db(tmp_path / "r.sqlite")
    con = sqlite3.connect(db)
    rows = [("five", "v0", "flat-3x2", s, "elsewhere:1:ab", 1e18) for s in range(3)]
    rows.append(("five", "v0", "flat-10x5", 0, "faraway:2:cd", time.time() + 600))
    con.executemany("INSERT INTO claims VALUES (?, ?, ?, ?, ?, ?)", rows)
    con.commit()
    con.close()
    with ResultStore(db) as store:
        status = {c["owner"]: c["status"] for c in store.claims()}
        assert status == {"elsewhere:1:ab": "impossible expiry", "faraway:2:cd": "other host"}
        got, _ = store.claim(
            "v0", [("five", "flat-3x2", 0), ("five", "flat-10x5", 0)], {"five": "x"}, "me:1:1", 60, 9
        )
        assert got == [("five", "flat-3x2", 0)]  # the impossible lease is not honoured, the other is
        store.release("me:1:1")
    assert main(["bench", "claims", "--db", str(db)]) == 0
    out = capsys.readouterr().out
    assert "elsewhere:1:ab: 2 cells, impossible expiry" in out and "faraway:2:cd: 1 cells, other host" in out
    assert main(["bench", "claims", "--db", str(db), "--clear"]) == 0
    assert "cleared 3 claims" in capsys.readouterr().err
    with ResultStore(db) as store:
        assert store.claims() == []


def _without_dac_override() -> None:
    """Root as an ordinary user for file permissions: CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH
    dropped from the bounding set, so the program exec'd next never holds them."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
        if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            raise OSError(ctypes.get_errno(), "PR_CAPBSET_DROP")
    _limited()


def _can_drop_dac_override() -> bool:
    r = subprocess.run(["true"], preexec_fn=_without_dac_override, capture_output=True)
    return r.returncode == 0


@pytest.mark.parametrize("where", ["file", "folder"])
def test_a_read_only_database_or_folder_is_one_line(tmp_path: Path, where: str) -> None:
    if os.geteuid() == 0 and not _can_drop_dac_override():
        pytest.skip("root without CAP_SETPCAP: permissions cannot be made to apply")
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="ca-env-ro-", dir="/tmp"))
    try:
        root.chmod(0o755)
        db = _db(root / "r.sqlite")
        before = db.read_bytes()
        if where == "file":  # the folder writable, the file not
            root.chmod(0o777)
            db.chmod(0o444)
        else:  # the file writable, its folder (where SQLite puts its journal) not
            root.chmod(0o555)
            db.chmod(0o666)
        argv = [sys.executable, "-m", "ca_env.cli", "bench", "run", "--suite", "v0", "--policy", "five",
                "--tasks", "flat-3x2", "--db", str(db), "--no-report", "--no-progress", "--workers", "1"]  # fmt: skip
        r = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=HANG_GUARD_S,
                           preexec_fn=_without_dac_override if os.geteuid() == 0 else _limited)  # fmt: skip
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr[-2000:]
        assert r.stderr.startswith("ca-env: error: ") and "read-only" in r.stderr
        assert db.read_bytes() == before
    finally:
        root.chmod(0o755)
        for p in root.iterdir():
            p.unlink()
        root.rmdir()


def test_a_full_disk_is_one_line_and_keeps_the_rows(tmp_path: Path) -> None:
    """A file-size limit stands for the full disk: SQLite's writes fail as they would there."""
    db = _db(tmp_path / "r.sqlite")
    stored = sqlite3.connect(db).execute("SELECT count(*) FROM results").fetchone()[0]

    def small_files() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (db.stat().st_size, db.stat().st_size))
        _limited()

    argv = [sys.executable, "-m", "ca_env.cli", "bench", "run", "--suite", "v0", "--policy", "five", "--policy",
            "eight", "--tasks", "flat-3x2", "flat-10x5", "--db", str(db), "--no-report", "--no-progress",
            "--workers", "1"]  # fmt: skip
    r = subprocess.run(
        argv, cwd=REPO, capture_output=True, text=True, timeout=HANG_GUARD_S, preexec_fn=small_files
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr[-2000:]
    # the first write to fail is SQLite's (its rows) or a cache file's (numba): one line either way
    assert "cannot write the results" in r.stderr or "File too large" in r.stderr, r.stderr
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA quick_check").fetchone()[0] == "ok"
    assert con.execute("SELECT count(*) FROM results WHERE policy = 'stay'").fetchone()[0] == stored


# ----------------------------------------------------------------------------- interrupts
NEVER_ENDING_RUN = """
import sys, time
from pathlib import Path
from ca_env.bench.cli import _end_on_sigterm
from ca_env.bench.runner import run_suite
from ca_env.bench.store import ResultStore
from ca_env.bench.suite import get_suite

def never_ends(suite, cell):
    Path(sys.argv[2], f"started-{cell.policy}-{cell.seed}").touch()
    while True:
        time.sleep(1)

if __name__ == "__main__":
    import signal
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job inherits SIG_IGN
    _end_on_sigterm()
    with ResultStore(sys.argv[1]) as store:
        try:
            run_suite(get_suite("v0"), store, ["five", "stay"], ["flat-3x2"], workers=2, progress=False,
                      cell_fn=never_ends)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            sys.exit(130)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_bench_run_ends_its_workers_on_a_signal_to_the_parent_alone(tmp_path: Path, sig: int) -> None:
    """The cells never end, so only killing the workers ends the run (the old pool waited for
    them); the claims are released, the workers gone."""
    script = tmp_path / "never.py"
    script.write_text(NEVER_ENDING_RUN)
    db = tmp_path / "r.sqlite"
    proc = subprocess.Popen([sys.executable, str(script), str(db), str(tmp_path)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True, preexec_fn=_limited)  # fmt: skip
    try:
        deadline = time.monotonic() + HANG_GUARD_S
        while len(list(tmp_path.glob("started-*"))) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, "the cells never started"
            time.sleep(0.2)
        workers = [
            int(p.name)
            for p in Path("/proc").iterdir()
            if p.name.isdigit() and _ppid(p) == proc.pid and b"resource_tracker" not in _cmdline(p)
        ]
        assert len(workers) == 2
        os.kill(proc.pid, sig)  # the parent alone, as `kill PID` does (not the process group)
        out, _ = proc.communicate(timeout=HANG_GUARD_S)
        assert proc.returncode == 130 and "interrupted" in out
        for pid in workers:
            assert not Path(f"/proc/{pid}").exists() or _state(pid) == "Z", pid
        assert sqlite3.connect(db).execute("SELECT count(*) FROM claims").fetchone()[0] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _ppid(proc_dir: Path) -> int:
    try:
        return int((proc_dir / "stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def _cmdline(proc_dir: Path) -> bytes:
    try:
        return (proc_dir / "cmdline").read_bytes()
    except OSError:
        return b""


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


def test_search_edits_are_strict(capsys: pytest.CaptureFixture[str]) -> None:
    for edits, message in (
        ("flip=nan", "finite number"),
        ("flip=0", "positive weight"),
        ("flap=1", "KIND=WEIGHT"),
    ):
        assert (
            main(["search", "--rules", "five", "--course", "3x2@flat", "--edits", edits, "--budget", "1"])
            == 2
        )
        err = capsys.readouterr().err
        assert err.startswith("ca-env: error: --edits") and message in err and err.count("\n") == 1, err


def test_search_writes_what_it_has_on_ctrl_c(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ca_env.search import engine

    real, calls = engine.mutate, []

    def interrupting(*args: object, **kw: object):  # noqa: ANN202
        calls.append(1)
        if len(calls) > 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(engine, "mutate", interrupting)
    out, log = tmp_path / "best.rules", tmp_path / "log.json"
    argv = ["search", "--rules", "five", "--course", "3x2@flat@rounds=20@seeds=1", "--budget", "50",
            "--out", str(out), "--log", str(log), "--quiet"]  # fmt: skip
    assert main(argv) == 130
    assert out.read_text().strip() and json.loads(log.read_text())["interrupted"] is True


def test_simulate_gif_budget_is_checked_before_the_run(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys
) -> None:  # noqa: ANN001
    from ca_env.core import render
    from ca_env.core.simulator import Simulator

    def never(*a: object, **k: object) -> None:
        raise AssertionError("ran before checking the GIF's budget")

    monkeypatch.setattr(Simulator, "run", never)
    # a window of 1000x1000 cells: 3 MB a frame even at 1 px a cell, 151 of them
    monkeypatch.setattr(render, "render_rgb", lambda *a, **k: np.zeros((1000, 1000, 3), np.uint8))
    argv = [
        "simulate",
        "--rules",
        "five",
        "--gif",
        str(tmp_path / "x.gif"),
        "--rounds",
        "1000",
        "--max-bytes",
        "64M",
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "GIF of 144 frames" in err and "over the memory bound" in err and err.count("\n") == 1, err
    assert not (tmp_path / "x.gif").exists()


def test_simulate_ctrl_c_writes_a_partial_gif_and_the_summary(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys
) -> None:  # noqa: ANN001
    from ca_env.core.simulator import Simulator

    real, calls = Simulator.run, []

    def interrupted(self, rounds, *a):  # noqa: ANN001, ANN202
        calls.append(rounds)
        if len(calls) > 2:
            raise KeyboardInterrupt
        return real(self, rounds, *a)

    monkeypatch.setattr(Simulator, "run", interrupted)
    gif = tmp_path / "x.gif"
    assert main(["simulate", "--rules", "five", "--gif", str(gif), "--rounds", "3000", "--json"]) == 130
    out = json.loads(capsys.readouterr().out)
    assert out["interrupted"] is True and out["rounds"] > 0
    from PIL import Image

    assert Image.open(gif).n_frames >= 2


def test_gif_frames_are_scaled_to_fit_the_bound_and_the_format(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ca_env.cli import _write_gif
    from ca_env.core.terrain import parse_terrain

    terrain = parse_terrain("flat")
    pos = np.array([[0, 0, 0], [1, 0, 0]])
    far = pos + [20000, 0, 0]  # a long run: 20000 cells of travel, 160000 px at 8 px a cell
    snaps = [(pos, np.zeros(2, np.uint8)), (far, np.zeros(2, np.uint8))]
    note = _write_gif(snaps, terrain, str(tmp_path / "a.gif"))
    assert "2 px cells" in note
    monkeypatch.setenv("CA_ENV_MAX_BYTES", "2M")
    note = _write_gif([snaps[0]] * 40 + [snaps[1]], terrain, str(tmp_path / "b.gif"))
    assert "frames kept" in note
    from PIL import Image

    with Image.open(tmp_path / "a.gif") as im:
        assert im.size[0] <= 65535


# ----------------------------------------------------------------------------- generated files
def test_names_are_escaped_and_json_is_strict(tmp_path: Path) -> None:
    from ca_env.bench.report import build_board, write_report

    db = _db(tmp_path / "r.sqlite")
    evil = tmp_path / "evil\n| 1 | injected | 999 |\n.rules"
    evil.write_text((REPO / "rules" / "five.rules").read_text())
    _copy_rows_as(db, str(evil))
    con = sqlite3.connect(db)
    con.execute("UPDATE results SET velocity = 9e999 WHERE policy = 'stay'")  # +inf, a REAL
    con.commit()
    con.close()
    with ResultStore(db, readonly=True) as store:
        board = build_board(V0, store.rows("v0"))
    write_report(board, tmp_path / "out", "test", gifs=False, plots=False)
    md = (tmp_path / "out" / "LEADERBOARD.md").read_text()
    assert not any(line.startswith("| 1 | injected") for line in md.splitlines())
    assert "evil\\n\\| 1 \\| injected" in md
    text = (tmp_path / "out" / "leaderboard.json").read_text()

    def refuse(token: str) -> None:
        raise ValueError(token)

    json.loads(text, parse_constant=refuse)  # no NaN / Infinity tokens
