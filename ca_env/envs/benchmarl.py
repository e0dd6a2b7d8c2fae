"""ca_env as a BenchMARL task: IPPO, MAPPO, IQL (and BenchMARL's other discrete-action
algorithms) train on the native TorchRL env (:mod:`ca_env.envs.torchrl`) with action masks.

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from ca_env.envs.benchmarl import CaEnvTask

    task = CaEnvTask.LOCOMOTION.get_from_yaml()          # ca_env/Locomotion-v1, the yaml below
    experiment = Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
                            model_config=MlpConfig.get_from_yaml(),
                            critic_model_config=MlpConfig.get_from_yaml(),
                            seed=0, config=ExperimentConfig.get_from_yaml())
    experiment.run()
    export_policy(experiment, "mappo.pt")                 # a ca_env policy: make_policy("mappo.pt")

The task configs ship with the package (``ca_env/envs/benchmarl_tasks/<task>.yaml``): ``env_id``
names the registered env, every other key is an env option passed as is to
:func:`ca_env.make_torchrl` (``max_cycles``, ``schedule``, ``shield``, ``reward``, ...), checked
by :class:`~ca_env.envs.config.EnvConfig` when the task is loaded. The group is ``"agents"``
(every module), the centralised critics of MAPPO / MASAC / QMIX read the env's global ``state``,
and the policies read ``("agents", "action_mask")`` (BenchMARL's masked categorical).

:func:`export_policy` writes a trained, parameter-shared MLP actor in the torch-native checkpoint
format (:mod:`ca_env.policies.torch_native`: tensors read back with ``weights_only=True``, the
layout and env settings as JSON), so the benchmark scores it without unpickling anything:
``ca-env bench run --policy mappo.pt``. Needs the ``benchmarl`` extra.
"""

from __future__ import annotations

import importlib.resources
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from benchmarl.environments.common import Task, TaskClass
from benchmarl.utils import _read_yaml_config
from torchrl.data import Composite
from torchrl.envs import EnvBase

from ca_env.envs.registration import env_config, make_torchrl
from ca_env.envs.torchrl import GROUP, LatticeTorchRLEnv

#: the folder of ``benchmarl/conf/task/<env_name>`` for BenchMARL's own runner
ENV_NAME = "ca_env"
#: the package folder holding the task configs
CONFIG_PACKAGE = "ca_env.envs"
CONFIG_DIR = "benchmarl_tasks"


def task_config_path(task: str) -> Path:
    """The shipped yaml of a task (``locomotion``, ``locomotion_spaced``, ``obstacles``, ``layers``)."""
    path = Path(
        str(importlib.resources.files(CONFIG_PACKAGE).joinpath(CONFIG_DIR).joinpath(f"{task.lower()}.yaml"))
    )
    if not path.is_file():
        raise ValueError(f"no BenchMARL task config {path.name} in {path.parent}")
    return path


def check_task_config(config: dict[str, Any], where: str) -> dict[str, Any]:
    """The config, checked: ``env_id`` a registered id and the rest valid env options (one line
    naming the file and what is wrong otherwise)."""
    config = dict(config)
    env_id = config.get("env_id")
    if not isinstance(env_id, str):
        raise ValueError(f"{where}: needs env_id, a registered ca_env id such as ca_env/Locomotion-v1")
    options = {k: v for k, v in config.items() if k != "env_id"}
    try:
        env_config(env_id, **options)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {err}") from None
    return config


class CaEnvTaskClass(TaskClass):
    """One ca_env task for BenchMARL: the env, its agent group, and which specs are which."""

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        if continuous_actions:
            raise ValueError(
                "ca_env's actions are discrete (9 moves x states): set prefer_continuous_actions"
            )
        config = dict(self.config)
        env_id = config.pop("env_id")
        return lambda: make_torchrl(
            env_id,
            num_worlds=num_envs,
            device=str(device),
            seed=0 if seed is None else int(seed),
            obs_dtype="float32",  # BenchMARL's models feed observations to Linear layers as they are
            **config,
        )

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(_lattice_env(env).max_cycles)

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return {GROUP: [f"module_{i}" for i in range(_lattice_env(env).modules)]}

    def observation_spec(self, env: EnvBase) -> Composite:
        return _group_entry(env, "observation")

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return _group_entry(env, "action_mask")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        spec = env.full_observation_spec_unbatched
        if "state" in spec.keys():
            return Composite({"state": spec["state"].clone()})
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        return ENV_NAME


def _lattice_env(env: EnvBase) -> LatticeTorchRLEnv:
    base = getattr(env, "base_env", env)  # BenchMARL hands over a TransformedEnv
    if not isinstance(base, LatticeTorchRLEnv):
        raise TypeError(f"expected ca_env's TorchRL env, got {type(base).__name__}")
    return base


def _group_entry(env: EnvBase, key: str) -> Composite:
    """The env's unbatched observation spec with only ``(GROUP, key)`` left."""
    spec = env.full_observation_spec_unbatched.clone()
    for other in list(spec.keys()):
        if other != GROUP:
            del spec[other]
    for other in list(spec[GROUP].keys()):
        if other != key:
            del spec[GROUP][other]
    return spec


class CaEnvTask(Task):
    """The ca_env tasks BenchMARL can run; ``get_from_yaml()`` reads the shipped config."""

    LOCOMOTION = None
    LOCOMOTION_SPACED = None
    OBSTACLES = None
    LAYERS = None

    @staticmethod
    def associated_class() -> type[TaskClass]:
        return CaEnvTaskClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with its config from ``path`` (default: the shipped yaml of this task)."""
        return self.configured(path)

    def configured(self, path: str | None = None, **options: Any) -> TaskClass:
        """The task from its yaml (``path`` or the shipped one) with ``options`` overriding env
        options of it (``max_cycles=50``, ``shield="local"``...), checked as the yaml is."""
        where = Path(path) if path is not None else task_config_path(self.name)
        config = check_task_config({**_read_yaml_config(str(where)), **options}, str(where))
        return self.get_task(config=config)


# ----------------------------------------------------------------------------- export
def shared_actor_mlp(experiment: Any, group: str = GROUP) -> torch.nn.Sequential:
    """The trained actor of ``group`` as one torch MLP (Linear, Tanh, ..., Linear): the network
    BenchMARL's parameter-shared MLP model builds. Anything else is refused with the reason."""
    from torchrl.modules.models.multiagent import MultiAgentMLP

    policy = experiment.group_policies[group]
    nets = [m for m in policy.modules() if isinstance(m, MultiAgentMLP)]
    if len(nets) != 1:
        raise ValueError(f"the {group} policy holds {len(nets)} MLPs; export needs BenchMARL's MLP model")
    net = nets[0]
    if not net.share_params:
        raise ValueError("export needs share_policy_params=True (one actor shared by every module)")
    mlp = net.get_stateful_net(copy=True)
    layers = list(mlp.children())
    linear = layers[0::2]
    between = layers[1::2]
    if (
        not linear
        or not all(isinstance(m, torch.nn.Linear) for m in linear)
        or len(between) != len(linear) - 1
        or not all(isinstance(m, torch.nn.Tanh) for m in between)
    ):
        raise ValueError(
            "export needs an MLP of Linear layers with Tanh between them (MlpConfig's default), got "
            + ", ".join(type(m).__name__ for m in layers)
        )
    return mlp


def export_policy(
    experiment: Any, path: str | Path, deterministic: bool = True, extra: dict[str, Any] | None = None
) -> Path:
    """Write the experiment's shared actor as a ca_env policy file (``.pt``, the torch-native
    format) and its meta beside it as ``.json``; ``make_policy(path)`` loads it back."""
    from ca_env.policies.torch_native import TORCH_FORMAT

    path = Path(path)
    if path.suffix != ".pt":
        raise ValueError(f"{path}: a ca_env torch policy file ends in .pt")
    task = experiment.task
    config = dict(task.config)
    env_id = config.pop("env_id")
    max_cycles = config.pop("max_cycles", None)
    env_cfg, _ = env_config(env_id, **config)
    mlp = shared_actor_mlp(experiment)
    actor = {k: v.detach().to("cpu", torch.float32).clone() for k, v in mlp.state_dict().items()}
    algorithm = type(experiment.algorithm_config).__name__.removesuffix("Config").lower()
    meta = {
        "format": TORCH_FORMAT,
        "algo": f"benchmarl_{algorithm}",
        "shield": env_cfg.shield,
        "deterministic": bool(deterministic),
        "env_id": env_id,
        "env_kwargs": {**config, "obs_range": env_cfg.obs_range, "num_states": env_cfg.num_states},
        "max_cycles": max_cycles,
        "seed": int(experiment.seed),
        "frames": int(getattr(experiment, "total_frames", 0)),
        "layout": {
            "activation": "tanh",
            "layers": [list(actor[k].shape) for k in actor if k.endswith("weight")],
        },
        **(extra or {}),
    }
    text = json.dumps(meta, indent=2, sort_keys=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": TORCH_FORMAT, "meta": text, "actor": actor}, path)
    path.with_suffix(".json").write_text(text + "\n", encoding="utf-8")
    return path
