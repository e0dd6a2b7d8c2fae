"""An RLlib ``MultiAgentEnv`` of our own over :class:`~ca_env.envs.parallel.LatticeParallelEnv`.

Ray's ``ParallelPettingZooEnv`` (2.60) resets in its constructor, loses the agent order, never
updates ``agents`` and calls ``render(mode)`` (``shared/design/ecosystem.md``). This adapter
does none of that: ``agents`` is refreshed every step to the agents that step's dicts are keyed
by (RLlib's checker requires every returned key to be in ``agents``; on the round that ends the
episode these are the agents receiving their final observation, and a further ``step`` raises
until ``reset``), every agent has its own entry in ``observation_spaces`` / ``action_spaces`` (and the
``get_*_space`` getters of the new API stack answer from them), ``__all__`` is set in
terminateds and truncateds, nothing is reset before the runner calls ``reset``, and
``render()`` takes no argument.

All agents are alike, so one RLModule serves them all: map every agent to one module with
``policy_mapping_fn=lambda aid, *a, **k: "shared"`` (:data:`SHARED_MODULE`).

Observations (``observation=``):

* ``"flat"`` (default): the module's one-hot neighbourhood flattened to ``Box(0, 1, (C*k*k,),
  float32)``, the numbers of the VecEnv slots as floats (RLlib's MLP encoders need floats).
  Masked-out actions run as "stay", as in plain PPO over the VecEnv.
* ``"masked"``: ``Dict(observations=<the flat Box>, action_mask=Box(0, 1, (9S,), float32))``,
  the layout RLlib's ``ActionMaskingTorchRLModule`` reads (key names included).

:class:`StayBiasedPPOModule` (flat) and :class:`StayBiasedMaskingPPOModule` (masked) are RLlib's
PPO torch modules with the initial "stay" logit raised at construction (``train/rllib_ppo.py``).

Needs the ``ray`` extra (``pip install 'ca-env[ray]'``) and torch.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.examples.rl_modules.classes.action_masking_rlm import ActionMaskingTorchRLModule

from ca_env.envs.parallel import LatticeParallelEnv

#: name of the one RLModule every agent maps to
SHARED_MODULE = "shared"
#: values of the ``observation`` argument
OBSERVATIONS = ("flat", "masked")


def shared_policy_mapping(agent_id: Any, *args: Any, **kwargs: Any) -> str:
    """Every module of the robot is driven by the same RLModule (parameter sharing)."""
    return SHARED_MODULE


class LatticeMultiAgentEnv(MultiAgentEnv):
    """The ParallelEnv as an RLlib MultiAgentEnv: every module an agent, one team reward.

    ``LatticeMultiAgentEnv(env_config)`` is how RLlib builds it (``env_config`` is the dict
    given to ``config.environment(LatticeMultiAgentEnv, env_config=...)``); keyword arguments
    work the same way. Keys: ``env_id`` (a registered id, default ``ca_env/Locomotion-v0``),
    ``observation`` ("flat" or "masked"), and any kwarg of ``ca_env.make`` (shape, terrain,
    obs_range, num_states, progress_weight, split_penalty, terminate_on_split, max_cycles,
    render_mode, ...), which overrides the id's defaults. RLlib's ``EnvContext`` extras
    (worker_index, ...) are attributes, not keys, so they never reach the env.
    """

    def __init__(self, config: dict[str, Any] | None = None, **kwargs: Any) -> None:
        from ca_env.envs.registration import make

        super().__init__()
        settings = {**dict(config or {}), **kwargs}
        env_id = settings.pop("env_id", "ca_env/Locomotion-v0")
        self.observation_kind = settings.pop("observation", "flat")
        if self.observation_kind not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {self.observation_kind!r}")
        self.env_id = env_id
        self.par: LatticeParallelEnv = make(env_id, **settings)
        self.render_mode = self.par.render_mode
        self.metadata = dict(self.par.metadata)
        self.max_cycles = self.par.max_cycles
        self.possible_agents = list(self.par.possible_agents)
        self.agents = []
        self._episode_over = True  # until the first reset
        self._agent_ids = set(self.possible_agents)
        cfg = self.par.config
        flat = spaces.Box(0.0, 1.0, (int(np.prod(cfg.obs_shape)),), dtype=np.float32)
        if self.observation_kind == "flat":
            obs_space: spaces.Space = flat
        else:
            mask = spaces.Box(0.0, 1.0, (cfg.num_actions,), dtype=np.float32)
            obs_space = spaces.Dict({"observations": flat, "action_mask": mask})
        action_space: spaces.Space = spaces.Discrete(cfg.num_actions)
        # one space object shared by all agents: identical agents, one RLModule
        self.observation_spaces = dict.fromkeys(self.possible_agents, obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, action_space)
        # the single-agent view RLlib falls back to (and uses to build the shared module)
        self.observation_space = obs_space
        self.action_space = action_space

    # ----------------------------------------------------------------- spaces
    # the dicts hold one object per agent, so every call returns the same object
    def get_observation_space(self, agent_id: Any) -> spaces.Space:
        try:
            return self.observation_spaces[agent_id]  # type: ignore[index]
        except KeyError:
            raise ValueError(
                f"unknown agent {agent_id!r} (agents are module_0..module_{len(self.possible_agents) - 1})"
            ) from None

    def get_action_space(self, agent_id: Any) -> spaces.Space:
        try:
            return self.action_spaces[agent_id]  # type: ignore[index]
        except KeyError:
            raise ValueError(
                f"unknown agent {agent_id!r} (agents are module_0..module_{len(self.possible_agents) - 1})"
            ) from None

    # ----------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, infos = self.par.reset(seed=seed, options=options)
        self.agents = list(self.par.agents)
        self._episode_over = False
        return self._convert(obs), infos

    def step(self, action_dict: dict[Any, Any]) -> tuple[dict, dict, dict, dict, dict]:  # type: ignore[override]
        if self._episode_over:
            raise RuntimeError(
                "step() called after the episode ended (terminated or truncated); call reset()"
            )
        obs, rewards, terminations, truncations, infos = self.par.step(action_dict)
        # the agents of this round: every dict below is keyed by them (their final observation
        # included when the round ends the episode, which RLlib needs to bootstrap a truncation)
        self.agents = list(rewards)
        self._episode_over = not self.par.agents
        terminateds = dict(terminations)
        truncateds = dict(truncations)
        terminateds["__all__"] = any(terminations.values())
        truncateds["__all__"] = any(truncations.values())
        return self._convert(obs, {str(a) for a in self.agents}), rewards, terminateds, truncateds, infos

    @property
    def episode_over(self) -> bool:
        """True once a step has ended the episode (all agents terminated or truncated)."""
        return self._episode_over

    def _convert(self, obs: dict[str, dict[str, np.ndarray]], keep: set[str] | None = None) -> dict:
        """ParallelEnv observations -> this env's layout, for the agents in ``keep`` (default all)."""
        names = [a for a in obs if keep is None or a in keep]
        if not names:
            return {}
        flat = np.stack([obs[a]["observation"] for a in names]).reshape(len(names), -1).astype(np.float32)
        if self.observation_kind == "flat":
            return dict(zip(names, flat, strict=True))
        masks = np.stack([obs[a]["action_mask"] for a in names]).astype(np.float32)
        return {a: {"observations": f, "action_mask": m} for a, f, m in zip(names, flat, masks, strict=True)}

    def render(self) -> np.ndarray | str | None:  # type: ignore[override]
        return self.par.render()

    def close(self) -> None:
        self.par.close()

    def state(self) -> np.ndarray:
        """The ParallelEnv's global view (a crop of cell categories centred on the robot)."""
        return self.par.state()


def register_rllib_envs() -> list[str]:
    """Make every ``ca_env`` id a Ray Tune env name, so ``config.environment("ca_env/Locomotion-v0",
    env_config={...})`` builds a :class:`LatticeMultiAgentEnv`. Returns the ids registered."""
    from ray.tune.registry import register_env

    from ca_env.envs.registration import registry

    for env_id in registry:
        register_env(env_id, functools.partial(_make_registered, env_id))
    return sorted(registry)


def _make_registered(env_id: str, env_config: dict[str, Any]) -> LatticeMultiAgentEnv:
    return LatticeMultiAgentEnv({**dict(env_config or {}), "env_id": env_id})


# ---------------------------------------------------------------------------- RLModules
def _raise_stay_logit(module: Any, bias: float) -> None:
    """Add ``bias`` to the initial logit of action 0 ("stay") of a PPO module's policy head."""
    if not bias:
        return
    import torch

    last = [m for m in module.pi.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias[0] += float(bias)


class StayBiasedPPOModule(DefaultPPOTorchRLModule):
    """RLlib's default PPO torch module whose initial "stay" logit is raised by
    ``model_config["stay_bias"]``, so a fresh policy rarely moves and a many-module robot does not
    split in its first rounds. The bias is built in at construction, so the learner's module and
    every env runner's copy start alike (no weight push that could race the first sample)."""

    def setup(self) -> None:
        super().setup()
        _raise_stay_logit(self, dict(self.model_config or {}).get("stay_bias", 0.0))  # type: ignore[arg-type]


class StayBiasedMaskingPPOModule(ActionMaskingTorchRLModule):
    """RLlib's action-masking PPO module (observations ``{"observations", "action_mask"}``, the
    ``observation="masked"`` layout) with the same raised initial "stay" logit."""

    def setup(self) -> None:
        super().setup()
        _raise_stay_logit(self, dict(self.model_config or {}).get("stay_bias", 0.0))  # type: ignore[arg-type]
