"""What every training script shares: config -> CLI flags, run names, envs, checkpoints, evaluation.

The scripts (``train/ppo.py``, ``train/maskable_ppo.py``, ``train/curriculum.py``) stay one file
each in the cleanrl manner; only the plumbing that would otherwise be copied lives here.

A checkpoint is the SB3 zip plus a member ``ca_env.json`` inside it (and the same JSON beside
it as ``<name>.json``) holding the algorithm, the env kwargs the network was trained on and the
whole training config, so :mod:`ca_env.policies.learned` can rebuild the exact observation encoding.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import inspect
import io
import json
import os
import re
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

# Spinning OpenMP workers lose most of their time on shared cores (see ca_env/envs/vec.py).
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

from ca_env.policies.checkpoint import CHECKPOINT_FORMAT, write_checkpoint_meta  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
C = TypeVar("C")


@dataclass
class TrainConfig:
    """Settings common to every script (each script subclasses this with its own defaults)."""

    exp_name: str = "ppo"
    """name of the experiment (part of the run name)"""
    env_id: str = "ca_env/Locomotion-v0"
    """registered env id (``ca_env.envs.registration``); the fields below override its kwargs"""
    shape: str = "10x5"
    """robot start block WxH"""
    terrain: str = "flat"
    """terrain spec, e.g. flat or step:x=16,h=2"""
    obs_range: int = 1
    """Chebyshev range r of the observation; r=1 (3x3) policies tabulate into rule files"""
    num_worlds: int = 16
    """worlds stepped together; the VecEnv has num_worlds * modules slots"""
    max_cycles: int = 200
    """rounds per episode (truncation)"""
    progress_weight: float = 10.0
    """team reward per cell of eastward centroid displacement per round"""
    split_penalty: float = 10.0
    """team reward -= split_penalty * (components - 1) after a round"""
    terminate_on_split: bool = True
    """end a world's episode as soon as the robot splits"""
    shield: Literal["local", "none"] = "local"
    """'local': also mask every move that could split the robot as far as its 3x3 window can tell
    (``ca_env.core.local.local_safety_table``), in training and in evaluation; 'none': legal masks only"""
    turns: Literal["all", "spaced", "own"] = "all"
    """'all': every module may move in every round (the env's semantics); 'spaced': in each round
    only the modules whose (x mod 3, y mod 3) is a randomly drawn class may move, so no mover sees
    another's change and each round is one valid sequential schedule (no split from two
    neighbours moving at once, the failure the paper's round-robin semantics never has); 'own': the
    paper's schedule, each module acts on what it sees at its own turn (env schedule='turns')"""
    reward: Literal["team", "local"] = "team"
    """'team': every module gets its world's reward (centroid displacement); 'local': each module
    gets the team reward plus progress_weight * (its own eastward step - the team's mean step),
    minus mover_split_penalty if it tried to move in a round that split the robot"""
    width_penalty: float = 0.0
    """team reward -= width_penalty * progress_weight * (growth of the robot's x extent, cells) per
    round: centroid progress alone pays for stretching the robot into a long line (it moves the
    centroid east as fast as walking does, for a while); with 1.0 stretching earns nothing"""
    mover_split_penalty: float = 50.0
    """'local' reward only: charged to every module that tried a move in a round ending in a split"""
    seed: int = 0
    """seed of the env streams, torch and numpy"""
    total_timesteps: int = 3_000_000
    """agent-steps to train (SB3 counts one per slot per round)"""
    learning_rate: float = 3e-4
    """Adam step size"""
    n_steps: int = 32
    """rounds per rollout (the batch is n_steps * num_envs agent-steps)"""
    batch_size: int = 0
    """minibatch size in agent-steps; 0: an eighth of the rollout (n_steps * slots), which divides it
    for every robot and num_worlds (SB3 warns on every run when the minibatch does not divide the
    rollout)"""
    n_epochs: int = 4
    """optimisation epochs per rollout"""
    gamma: float = 0.98
    """discount per round"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """PPO clip"""
    ent_coef: float = 0.01
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    stay_bias: float = 3.0
    """added to the initial logit of 'stay': a fresh policy then moves rarely, so a robot of many
    modules does not split in its first rounds and episodes last long enough to learn from"""
    net_arch: str = "64,64"
    """hidden layer widths of the policy and value MLPs, comma separated"""
    torch_threads: int = 1
    """torch intra-op threads (the machine is shared)"""
    runs_dir: str = "runs"
    """TensorBoard logs go to runs_dir/run_name"""
    save_path: str = ""
    """checkpoint path (default runs_dir/run_name/model.zip)"""
    resume: str = ""
    """continue training from this checkpoint (its weights and optimizer state)"""
    progress_bar: bool = True
    """show SB3's progress bar (needs tqdm and rich)"""
    eval_rounds: int = 1000
    """rounds of the closing evaluation, the benchmark's protocol (0 skips it)"""
    eval_batch: int = 16
    """seeds of the closing evaluation (one world each)"""


# ----------------------------------------------------------------------------- config -> CLI
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings (the string literal under each field) of a dataclass and its bases."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, nxt in zip(body, body[1:], strict=False):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = nxt.value.value.strip()
    return docs


def parse_config(cls: type[C], argv: list[str] | None = None, description: str | None = None) -> C:
    """A config dataclass from the command line, through tyro: one ``--field-name`` flag per field,
    help from its docstring, ``Literal[...]`` choices enforced, booleans ``--flag/--no-flag``.
    A bad flag or value is one line on stderr (tyro's boxed message, flattened) and exit status 2,
    not a traceback from deep inside the run."""
    import tyro

    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(cls, args=argv, description=description or (cls.__doc__ or "").strip())
    except SystemExit as exc:
        text = captured.getvalue()
        if exc.code not in (0, None):
            prog = Path(sys.argv[0]).name or "train"
            print(f"{prog}: error: {_one_line(text)}", file=sys.stderr)
        else:
            sys.stderr.write(text)
        raise


_BOX = re.compile(r"\x1b\[[0-9;]*m|[\u2500-\u257f]")


def _one_line(text: str) -> str:
    """tyro's error box as one line: title, then the message, without the help pointers."""
    lines = [line.strip() for line in _BOX.sub(" ", text).splitlines()]
    kept: list[str] = []
    for line in lines:
        if line.startswith(("For full helptext", "Argument helptext")):
            break
        if line:
            kept.append(" ".join(line.split()))
    if not kept:
        return text.strip() or "bad command line"
    title, rest = kept[0], " ".join(kept[1:])
    if not rest or rest.startswith(title):  # "Unrecognized options: Unrecognized options: ..."
        return rest or title
    return f"{title}: {rest}"


def cli(main: Callable[[Any], Any], cls: type, argv: list[str] | None = None) -> None:
    """A script's entry point: its config from the command line, then ``main``; a checkpoint
    that cannot be used (``--resume`` of a missing, damaged or hostile file) or an input over the
    memory bound is one line on stderr and exit status 2, not a traceback."""
    from ca_env.core.limits import MemoryBoundError
    from ca_env.policies.checkpoint import CheckpointError

    cfg = parse_config(cls, argv)
    try:
        main(cfg)
    except (CheckpointError, MemoryBoundError) as err:
        print(f"{Path(sys.argv[0]).name or 'train'}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def run_name(cfg: TrainConfig) -> str:
    """cleanrl's run name: env id, experiment, seed and start time."""
    return f"{cfg.env_id.replace('/', '-')}__{cfg.exp_name}__{cfg.seed}__{int(time.time())}"


def net_arch(cfg: TrainConfig) -> list[int]:
    try:
        widths = [int(w) for w in cfg.net_arch.split(",") if w.strip()]
    except ValueError:
        raise ValueError(f"--net-arch must be comma-separated integers, got {cfg.net_arch!r}") from None
    if not widths or min(widths) < 1:
        raise ValueError(f"--net-arch needs at least one positive width, got {cfg.net_arch!r}")
    return widths


# ----------------------------------------------------------------------------- envs
#: --turns -> the env's ``schedule``
SCHEDULE_OF_TURNS = {"all": "round", "spaced": "spaced", "own": "turns"}


def env_kwargs(cfg: TrainConfig, shape: str | None = None, terrain: str | None = None) -> dict[str, Any]:
    """The kwargs that define what the network sees and is rewarded for: the env does the rest
    (schedule, shield and reward shaping are its options, see ca_env.envs.config.EnvConfig)."""
    # a script whose config lacks a shaping field (train/rllib_ppo.py) gets the env's default
    shield, turns, reward = (
        getattr(cfg, k, d) for k, d in (("shield", "none"), ("turns", "all"), ("reward", "team"))
    )
    for flag, value, choices in (
        ("--shield", shield, ("local", "none")),
        ("--turns", turns, tuple(SCHEDULE_OF_TURNS)),
        ("--reward", reward, ("team", "local")),
    ):
        if value not in choices:
            raise ValueError(f"{flag} must be one of {', '.join(choices)}; got {value!r}")
    return {
        "shape": shape or cfg.shape,
        "terrain": terrain or cfg.terrain,
        "obs_range": cfg.obs_range,
        "num_states": 1,
        "progress_weight": cfg.progress_weight,
        "split_penalty": cfg.split_penalty,
        "terminate_on_split": cfg.terminate_on_split,
        "max_cycles": cfg.max_cycles,
        "schedule": SCHEDULE_OF_TURNS[turns],
        "shield": shield,
        "reward": reward,
        "mover_split_penalty": getattr(cfg, "mover_split_penalty", 0.0) if reward == "local" else 0.0,
        "width_penalty": getattr(cfg, "width_penalty", 0.0),
    }


def make_env(
    cfg: TrainConfig, num_worlds: int | None = None, shape: str | None = None, terrain: str | None = None
):
    """The VecEnv over ``num_worlds`` worlds, wrapped in VecMonitor."""
    from stable_baselines3.common.vec_env import VecMonitor

    from ca_env.envs.registration import make_vec

    env = make_vec(
        cfg.env_id, num_worlds=num_worlds or cfg.num_worlds, seed=cfg.seed, **env_kwargs(cfg, shape, terrain)
    )
    return VecMonitor(env)


def setup(cfg: TrainConfig) -> tuple[str, Path]:
    """Torch threads; returns the TensorBoard folder ``runs_dir/run_name`` and the checkpoint path
    (default ``runs_dir/run_name/model.zip``)."""
    import torch

    torch.set_num_threads(max(1, cfg.torch_threads))
    run_dir = Path(cfg.runs_dir) / run_name(cfg)
    path = Path(cfg.save_path) if cfg.save_path else run_dir / "model.zip"
    return str(run_dir), path


def minibatch_size(cfg: TrainConfig, num_envs: int) -> int:
    """``--batch-size``, or with 0 an eighth of the rollout ``n_steps * num_envs``."""
    if cfg.batch_size < 0:
        raise ValueError(f"--batch-size must be >= 0, got {cfg.batch_size}")
    return cfg.batch_size or max(2, cfg.n_steps * num_envs // 8)


def ppo_kwargs(cfg: TrainConfig, num_envs: int | None = None) -> dict[str, Any]:
    """SB3 PPO / MaskablePPO arguments of a config (``num_envs`` resolves ``--batch-size 0``)."""
    import torch

    widths = net_arch(cfg)
    if cfg.batch_size == 0 and num_envs is None:
        raise ValueError("ppo_kwargs needs num_envs to size the default minibatch (--batch-size 0)")
    return {
        "learning_rate": cfg.learning_rate,
        "n_steps": cfg.n_steps,
        "batch_size": minibatch_size(cfg, num_envs or 0),
        "n_epochs": cfg.n_epochs,
        "gamma": cfg.gamma,
        "gae_lambda": cfg.gae_lambda,
        "clip_range": cfg.clip_range,
        "ent_coef": cfg.ent_coef,
        "vf_coef": cfg.vf_coef,
        "policy_kwargs": {"net_arch": {"pi": widths, "vf": widths}, "activation_fn": torch.nn.Tanh},
        "seed": cfg.seed,
        "device": "cpu",
        "verbose": 1,
    }


def build_model(algo_cls, cfg: TrainConfig, env, tb_dir: str | None):
    """A fresh model (its 'stay' logit raised by ``stay_bias``), or the ``--resume`` checkpoint
    attached to ``env``."""
    # the checkpoint's train_config then records the minibatch size actually used
    cfg.batch_size = minibatch_size(cfg, env.num_envs)
    if cfg.resume:
        return resume_model(algo_cls, cfg, env, tb_dir)
    import torch

    model = algo_cls("MlpPolicy", env, tensorboard_log=tb_dir, **ppo_kwargs(cfg, env.num_envs))
    with torch.no_grad():
        model.policy.action_net.bias[0] += cfg.stay_bias  # action 0 is "stay"
    return model


#: settings a resumed run takes from the checkpoint's own training config (``train_config`` in
#: its ca_env.json): those that define the optimisation problem. The rest (learning rate,
#: entropy and value weights, epochs, minibatch) are this run's, so a run can continue with,
#: e.g., a lower ent_coef.
RESUMED_SETTINGS = ("n_steps", "gamma", "gae_lambda", "clip_range", "net_arch")


def resume_model(algo_cls, cfg: TrainConfig, env, tb_dir: str | None):
    """A model for ``--resume``, rebuilt without SB3's ``load`` (which unpickles the zip's
    ``data`` member, so a crafted checkpoint would run code): a fresh model of the checkpoint's
    layout, its policy weights and Adam state read with ``weights_only=True`` through the same
    bounded readers as ``make_policy``, and its step count from the zip's plain JSON. What is
    not restored (the RNG streams, the last observation) starts fresh, as a new rollout does."""
    from ca_env.policies.checkpoint import (
        CheckpointError,
        load_torch_weights,
        read_checkpoint_config,
        read_sb3_zip,
        sb3_member,
        sb3_plain_data,
    )

    path = Path(cfg.resume)
    if not path.is_file():
        raise CheckpointError(f"--resume {path}: no such checkpoint file")
    meta = read_checkpoint_config(path)
    if meta["env_kwargs"]["obs_range"] != cfg.obs_range:
        raise CheckpointError(
            f"{path}: trained with obs_range {meta['env_kwargs']['obs_range']}, --obs-range is {cfg.obs_range}"
        )
    expected = "maskable_ppo" if algo_cls.__name__ == "MaskablePPO" else "ppo"
    if meta["algo"] != expected:
        raise CheckpointError(f"{path}: a {meta['algo']} checkpoint; this script resumes {expected} ones")
    net = read_sb3_zip(path)
    saved = meta.get("train_config") if isinstance(meta.get("train_config"), dict) else {}
    for key in RESUMED_SETTINGS:
        value = saved.get(key)
        if value is not None and type(value) is type(getattr(cfg, key)):
            setattr(cfg, key, value)
    data = sb3_plain_data(path)
    widths = [int(w) for w in cfg.net_arch.split(",") if w.strip()]
    model = algo_cls("MlpPolicy", env, tensorboard_log=tb_dir, **ppo_kwargs(cfg, env.num_envs))
    try:
        model.policy.load_state_dict(net.state_dict, strict=True)
    except (RuntimeError, ValueError) as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(
            f"{path}: its weights do not fit a {widths} network ({first[:200]}); pass the --net-arch "
            "it was trained with"
        ) from None
    optimizer = load_torch_weights(sb3_member(path, "policy.optimizer.pth"), f"{path}: policy.optimizer.pth")
    params = [p for group in model.policy.optimizer.param_groups for p in group["params"]]
    try:
        state = optimizer["state"]
        for index, slot in state.items():
            for name in ("exp_avg", "exp_avg_sq"):
                if tuple(slot[name].shape) != tuple(params[index].shape):
                    raise ValueError(f"state {index}.{name} has shape {tuple(slot[name].shape)}")
        model.policy.optimizer.load_state_dict(optimizer)
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as err:
        raise CheckpointError(
            f"{path}: policy.optimizer.pth is not this network's Adam state ({err})"
        ) from None
    for group in model.policy.optimizer.param_groups:  # this run's step size, not the saved one
        group["lr"] = cfg.learning_rate
    steps = data.get("num_timesteps", 0)
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
        raise CheckpointError(f"{path}: num_timesteps {steps!r} is not a step count")
    model.num_timesteps = steps
    model._n_updates = data.get("_n_updates", 0) if isinstance(data.get("_n_updates"), int) else 0
    return model


# ----------------------------------------------------------------------------- logging
def metrics_callback(modules_of: Any = None):
    """An SB3 callback logging the finished worlds' episode metrics (velocity, splits)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeMetrics(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.velocity: list[float] = []
            self.split: list[float] = []
            self.length: list[float] = []

        def _on_step(self) -> bool:
            n = self.training_env.get_attr("modules")[0]
            for info in self.locals["infos"][::n]:  # one slot per world
                m = info.get("metrics")
                if m is not None:
                    self.velocity.append(m["velocity"])
                    self.split.append(float(m["components"] > 1))
                    self.length.append(m["round"])
            return True

        def _on_rollout_end(self) -> None:
            if self.velocity:
                self.logger.record("episode/velocity", float(np.mean(self.velocity)))
                self.logger.record("episode/split_fraction", float(np.mean(self.split)))
                self.logger.record("episode/rounds", float(np.mean(self.length)))
                self.velocity, self.split, self.length = [], [], []

    return EpisodeMetrics()


# ----------------------------------------------------------------------------- checkpoints
def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_checkpoint(
    model, cfg: TrainConfig, path: Path, algo: str, extra: dict[str, Any] | None = None
) -> Path:
    """The SB3 zip with ``ca_env.json`` inside, and the same JSON beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "algo": algo,
        "shield": cfg.shield,
        "env_id": cfg.env_id,
        "env_kwargs": env_kwargs(cfg),
        "train_config": dataclasses.asdict(cfg),
        "num_timesteps": int(model.num_timesteps),
        "commit": git_commit(),
        "command": " ".join(sys.argv),
        **(extra or {}),
    }
    return write_checkpoint_meta(path, meta)


def update_checkpoint_meta(path: Path, **extra: Any) -> None:
    """Add keys (e.g. the evaluation) to the JSON beside the checkpoint."""
    side = Path(path).with_suffix(".json")
    meta = json.loads(side.read_text(encoding="utf-8"))
    meta.update(extra)
    side.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")


# ----------------------------------------------------------------------------- evaluation
def evaluate(
    policy, shape: str = "10x5", terrain: str = "flat", batch: int = 16, seed: int = 0, rounds: int = 1000
) -> dict:
    """The benchmark's protocol (:func:`ca_env.bench.protocol.evaluate`) on seeds
    ``seed .. seed + batch - 1`` of one task, summarised over the seeds."""
    from ca_env.bench.protocol import evaluate as evaluate_cell
    from ca_env.bench.suite import make_task

    task = make_task("train-eval", "ca_env/Locomotion-v0", shape, terrain, rounds, None, "closing evaluation")
    start = time.perf_counter()
    cells = [evaluate_cell(policy, task, s).metrics for s in range(seed, seed + batch)]
    wall = time.perf_counter() - start
    velocities = [m.velocity for m in cells]
    return {
        "shape": shape,
        "terrain": terrain,
        "batch": batch,
        "seed": seed,
        "rounds": rounds,
        "velocity_mean": float(np.mean(velocities)),
        "velocity_min": float(np.min(velocities)),
        "velocity_max": float(np.max(velocities)),
        "split_worlds": int(sum(m.splits > 0 for m in cells)),
        "deadlocked_worlds": int(sum(m.deadlock_round is not None for m in cells)),
        "wall_s": wall,
    }


def finish(
    model, cfg: TrainConfig, path: Path, algo: str, train_wall: float, extra: dict | None = None
) -> dict:
    """Save, tabulate (r=1), evaluate with PolicyRunner, print and record the numbers."""
    from ca_env.policies.learned import LearnedPolicy

    agent_steps = int(model.num_timesteps)
    report: dict[str, Any] = {
        "train_wall_s": round(train_wall, 1),
        "agent_steps": agent_steps,
        "agent_steps_per_s": round(agent_steps / max(train_wall, 1e-9), 1),
        **(extra or {}),
    }
    save_checkpoint(model, cfg, path, algo, {"training": report})
    policy = LearnedPolicy.load(path)
    if cfg.obs_range == 1:
        from ca_env.policies.table import LookupTablePolicy, legal_masks_of, neighbourhood_space

        table = LookupTablePolicy.from_policy(policy, name=path.stem)
        legal = legal_masks_of(neighbourhood_space())
        if ((legal >> table.moves) & 1 & (table.moves != 0)).any():
            rules_path = table.save_rules(
                path.with_suffix(".rules"),
                comment=f"{path.name}: learned {algo} policy, tabulated on every 3x3 input",
            )
            report["rules"] = str(rules_path)
        else:  # a rule file needs at least one rule
            report["rules"] = None
            print(f"{path}: the policy never moves; no rule file written")
    if cfg.eval_rounds > 0:
        report["evaluation"] = evaluate(policy, cfg.shape, cfg.terrain, cfg.eval_batch, 0, cfg.eval_rounds)
    update_checkpoint_meta(path, training=report)
    print(json.dumps({"checkpoint": str(path), **report}, indent=2))
    return report
