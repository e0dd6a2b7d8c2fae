"""The PettingZoo ParallelEnv: every module of a lattice robot is an agent."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ca_env.core.geometry import MODULE
from ca_env.core.observe import categories_from_observation
from ca_env.envs.batched import LatticeBatch
from ca_env.envs.config import EnvConfig
from ca_env.envs.rendering import RENDER_MODES, WorldPainter, check_render_mode


class InvalidActionError(ValueError):
    """An action dict or array that does not fit the env: names the agent and the value."""


class SeedStream:
    """Seeds for successive resets: ``reset(seed=s)`` uses s itself (so a Simulator with the
    same seed sees the same schedule); a later ``reset()`` draws the next seed from s."""

    def __init__(self) -> None:
        self._rng: np.random.Generator | None = None

    def next(self, seed: int | None) -> int:
        if seed is not None:
            if int(seed) < 0:
                raise ValueError(f"seed must be >= 0, got {seed}")
            self._rng = np.random.default_rng(int(seed))
            return int(seed)
        if self._rng is None:
            self._rng = np.random.default_rng()
        return int(self._rng.integers(0, 2**62))


def show_value(value: Any) -> str:
    """repr of a user value, numpy scalars shown as plain numbers."""
    return repr(value.item() if isinstance(value, np.generic) else value)


def validate_actions(actions: Any, agents: list[str], index: dict[str, int], num_actions: int) -> np.ndarray:
    """Action dict keyed by the live agents -> (N,) int64, or a one-line error naming the culprit."""
    if not isinstance(actions, dict):
        raise InvalidActionError(f"actions must be a dict keyed by agent name, got {type(actions).__name__}")
    if len(actions) != len(agents) or any(a not in actions for a in agents):
        missing = [a for a in agents if a not in actions]
        unknown = [k for k in actions if k not in index]
        if unknown:
            raise InvalidActionError(
                f"unknown agent {unknown[0]!r} in actions (agents are module_0..module_{len(index) - 1})"
            )
        if missing:
            raise InvalidActionError(
                f"no action for agent {missing[0]!r} ({len(missing)} live agents missing); every live agent must act"
            )
        dead = [k for k in actions if k not in agents]
        raise InvalidActionError(f"action for agent {dead[0]!r}, which is no longer live")
    values = [actions[a] for a in agents]
    arr = np.asarray(values)
    if arr.shape != (len(agents),) or arr.dtype.kind not in "iu":
        for a, v in zip(agents, values, strict=True):
            if np.ndim(v) != 0 or np.asarray(v).dtype.kind not in "iu":
                raise InvalidActionError(
                    f"action {show_value(v)} for agent {a!r} is not an integer in 0..{num_actions - 1}"
                )
    arr = arr.astype(np.int64, copy=False)
    bad = (arr < 0) | (arr >= num_actions)
    if bad.any():
        k = int(np.argmax(bad))
        raise InvalidActionError(
            f"action {show_value(values[k])} for agent {agents[k]!r} is outside Discrete({num_actions})"
        )
    return arr


class LatticeAgents:
    """What the parallel and the AEC view share: the lattice, its agents, spaces and pictures.

    Both views take the same arguments (documented on :class:`LatticeParallelEnv`); only how
    a round is played differs.
    """

    def __init__(
        self,
        shape: str = "10x5",
        terrain: str = "flat",
        scheduler: str = "round-robin",
        obs_range: int = 2,
        num_states: int = 1,
        progress_weight: float = 1.0,
        split_penalty: float = 1.0,
        terminate_on_split: bool = False,
        check_connectivity: bool = True,
        max_cycles: int = 500,
        render_mode: str | None = None,
        schedule: str = "round",
        shield: str = "none",
        reward: str = "team",
        mover_split_penalty: float = 0.0,
        width_penalty: float = 0.0,
        support: str = "none",
    ) -> None:
        self.config = EnvConfig(
            shape=shape,
            terrain=terrain,
            scheduler=scheduler,
            obs_range=obs_range,
            num_states=num_states,
            progress_weight=progress_weight,
            split_penalty=split_penalty,
            terminate_on_split=terminate_on_split,
            check_connectivity=check_connectivity,
            schedule=schedule,
            shield=shield,
            reward=reward,
            mover_split_penalty=mover_split_penalty,
            width_penalty=width_penalty,
            support=support,
        ).validated()
        if int(max_cycles) < 1:
            raise ValueError(f"max_cycles must be >= 1, got {max_cycles}")
        self.max_cycles = int(max_cycles)
        self.render_mode = check_render_mode(render_mode)
        self._seeds = SeedStream()
        self.lattice = LatticeBatch(self.config, batch=1, seed=0)
        n = self.lattice.world.modules
        self.possible_agents = [f"module_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.observation_spaces = {
            a: spaces.Dict(
                {
                    "observation": spaces.Box(0, 1, self.config.obs_shape, dtype=np.int8),
                    "action_mask": spaces.Box(0, 1, (self.config.num_actions,), dtype=np.int8),
                }
            )
            for a in self.possible_agents
        }
        self.action_spaces: dict[str, spaces.Discrete] = {
            a: spaces.Discrete(self.config.num_actions) for a in self.possible_agents
        }
        _, depth, height, width = self.lattice.world.cells.shape
        self._state_hw = (height, width)
        self.state_space = spaces.Box(0, MODULE + num_states - 1, (depth, height, width), dtype=np.uint8)
        self._painter = WorldPainter()

    def observation_space(self, agent: str) -> spaces.Dict:
        try:
            return self.observation_spaces[agent]
        except KeyError:
            raise InvalidActionError(f"unknown agent {agent!r}") from None

    def action_space(self, agent: str) -> spaces.Discrete:
        try:
            return self.action_spaces[agent]
        except KeyError:
            raise InvalidActionError(f"unknown agent {agent!r}") from None

    def state(self) -> np.ndarray:
        return self.lattice.state_crop(0, self._state_hw[1], self._state_hw[0])

    def render(self) -> np.ndarray | str | None:
        return self._painter.render(self.lattice, self.render_mode)

    def _render_human(self) -> None:
        """PettingZoo's convention: ``human`` mode draws on reset and on every step by itself."""
        if self.render_mode == "human":
            self.render()

    def close(self) -> None:
        self._painter.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_painter"] = WorldPainter(self._painter.cell_px)
        return state


class LatticeParallelEnv(LatticeAgents, ParallelEnv):
    """Decentralized locomotion of a self-reconfigurable lattice robot, every module an agent.

    ## Description

    A robot of N square modules starts as a W x H block (``shape="10x5"``; ``"10x5x2"`` stacks
    two layers that touch face to face) on a terrain. Modules move one cell at a time in the
    plane of their layer: a slide along a neighbour's face or a convex turn around a neighbour's
    corner (the sliding-cube model of Butler, Kotay, Rus and Tomita). The team is rewarded for
    moving the robot east and penalised for breaking it apart.

    **What a step is depends on ``schedule``.** ``"round"`` (default): one step is one round;
    all actions are chosen on the round's opening observations, then executed one module at a
    time in a fresh random order; a move that is no longer legal when its turn comes (another
    module took the cell or the pivot moved away) is skipped and counted in
    ``infos["skipped_moves"]``. A rule set run this way behaves like
    ``Simulator(rules, scheduler="sync")``. ``"turns"``: the paper's random round-robin, where
    each module looks again at its own turn; one step is the next batch of turns of the round
    that are far enough apart (more than ``obs_range + 1`` cells) to share one observation, the
    other modules may only stay (their masks say so), and a round takes several steps. A rule
    set run this way reproduces the compiled ``Simulator`` move by move. ``"spaced"``: as
    ``"round"``, but in each round only the modules whose ``(x mod 3, y mod 3)`` equals a class
    drawn per world may move, so no mover sees another's change (each round is one valid
    sequential schedule). ``shield="local"`` also masks every move that could split the robot as
    far as its 3x3 window can tell (:func:`ca_env.core.local.local_safety_table`).

    ## Action Space

    ``Discrete(9)`` per agent: 0 stay, then the 8 compass moves N, NE, E, SE, S, SW, W, NW
    (``ca_env.core.geometry.DIRECTIONS``). With ``num_states=S > 1`` it is ``Discrete(9 * S)``:
    action ``a`` moves in direction ``a % 9`` and takes state ``a // 9``.
    An action that is masked out (illegal at the round's opening) is executed as "stay" and
    counted in ``infos["illegal_actions"]``; an action outside the space, or a missing or
    unknown agent key, raises :class:`InvalidActionError` naming the agent and the value.

    ## Observation Space

    ``Dict(observation=Box(0, 1, (C, 2r+1, 2r+1), int8), action_mask=Box(0, 1, (9S,), int8))``.
    ``observation`` is the module's Moore neighbourhood of range ``obs_range`` (r, default 2; the
    5- and 8-rule sets read range 2; r=1 is the 3x3 Moore neighbourhood), row ``dy + r`` and column
    ``dx + r``, one-hot channels free / module / obstacle plus one channel per bit of a
    neighbour's state (none when ``num_states=1``). ``action_mask`` marks the legal actions
    (stay always). ``ca_env.core.observe.categories_from_observation`` turns an observation back
    into the cell categories a :class:`ca_env.policies.Policy` reads. ``state()`` is a fixed-size
    crop of cell categories (EMPTY 0, OBSTACLE 1, MODULE + s) centred on the robot, shape
    ``state_space.shape == (layers, rows, columns)``.

    ## Rewards

    With ``reward="team"`` (default) one shared team reward per step, the same for every agent:
    ``progress_weight * (centroid x after - centroid x before) - split_penalty * (components - 1)``,
    where components are the face-connected pieces counted after the round (the penalty is
    charged on the step that ends a round). ``reward="local"`` adds per module
    ``progress_weight * (its own eastward step - the team's mean step)`` (zero-sum over the team)
    and charges ``mover_split_penalty`` to each module that tried a move in a round that ended in
    a split. ``width_penalty`` charges every module ``progress_weight * width_penalty`` per cell
    of growth of the robot's x extent (centroid progress alone pays for stretching into a line).

    ## Episode End

    Truncation after ``max_cycles`` steps (all agents at once; a step is a round unless
    ``schedule="turns"``, PettingZoo's convention). With
    ``terminate_on_split=True`` the episode terminates as soon as the robot is in several pieces.
    ``infos[agent]`` (one shared dict) carries round, displacement, velocity, components,
    largest_component, moves, illegal_actions and skipped_moves of the round, and their totals;
    ``refused_moves_total`` (moves the support rule refused), ``airborne`` (no module touches the
    terrain now), ``airborne_rounds``, ``deadlock_round`` and ``livelock_round`` (None: never).

    ## Arguments

    ``shape`` ("10x5"), ``terrain`` ("flat"; e.g. "step:x=20,h=3", see ``ca_env.core.terrain``),
    ``scheduler`` ("round-robin"), ``obs_range`` (2), ``num_states`` (1), ``progress_weight`` (1.0),
    ``split_penalty`` (1.0), ``terminate_on_split`` (False), ``check_connectivity`` (True),
    ``max_cycles`` (500, steps), ``render_mode`` (None, "human", "rgb_array" or "ansi"),
    ``schedule`` ("round", "turns" or "spaced"), ``shield`` ("none" or "local"), ``reward``
    ("team" or "local"), ``mover_split_penalty`` (0.0), ``width_penalty`` (0.0), ``support``
    ("none", the paper's model, or "ground": a move that would leave no module touching the floor or
    an obstacle is refused at execution and counted in ``refused_moves_total``).

    ## Version History

    * v1: ``schedule="turns"`` by default (the paper's semantics, the benchmark's protocol).
    * v0: initial version; ``schedule``, ``shield`` and the reward shaping became options (their
      defaults are v0's behaviour).

    ## Example

        >>> import ca_env
        >>> env = ca_env.make("ca_env/Locomotion-v0", shape="3x2", max_cycles=5)
        >>> obs, infos = env.reset(seed=0)
        >>> env.agents
        ['module_0', 'module_1', 'module_2', 'module_3', 'module_4', 'module_5']
        >>> obs["module_0"]["observation"].shape, obs["module_0"]["action_mask"].tolist()
        ((3, 5, 5), [1, 0, 0, 0, 0, 0, 0, 0, 1])
        >>> obs, rewards, terminations, truncations, infos = env.step({a: 0 for a in env.agents})
        >>> rewards["module_0"], infos["module_0"]["round"]
        (0.0, 1)
    """

    metadata = {
        "name": "ca_env_lattice_v0",
        "render_modes": RENDER_MODES,
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        """Arguments as :class:`LatticeAgents` (listed under ## Arguments)."""
        LatticeAgents.__init__(self, *args, **kwargs)
        self._obs, self._mask, self._legal = self.lattice.observe()

    # ----------------------------------------------------------------- API
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.lattice.reset(self._seeds.next(seed))
        self._painter.new_episode()
        self.agents = self.possible_agents[:]
        self._obs, self._mask, self._legal = self.lattice.observe()
        info = self.lattice.metrics(0)
        self._render_human()
        return self._observations(), dict.fromkeys(self.agents, info)

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError(
                "step() called on an env whose episode has ended (or never began); call reset()"
            )
        acts = validate_actions(actions, self.agents, self._index, self.config.num_actions)
        self._obs, self._mask, self._legal, rewards, terminated, _ = self.lattice.step(
            acts[None, :], self._legal
        )
        term = bool(terminated[0])
        trunc = bool(self.lattice.steps[0] >= self.max_cycles)
        agents = self.agents
        obs = self._observations()
        info = self.lattice.metrics(0)
        out = (
            obs,
            {a: float(rewards[0, self._index[a]]) for a in agents},
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc and not term),
            dict.fromkeys(agents, info),
        )
        if term or trunc:
            self.agents = []
        self._render_human()
        return out

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        obs, mask = self._obs[0], self._mask[0]
        return {
            a: {"observation": obs[i], "action_mask": mask[i]} for i, a in enumerate(self.possible_agents)
        }

    def categories(self) -> np.ndarray:
        """(N, 2r+1, 2r+1) uint8 cell categories every module sees now (what policies read)."""
        return categories_from_observation(self._obs[0], self.config.num_states)

    def legal_moves(self) -> np.ndarray:
        """(N,) int64 9-bit legal-move masks of the current observations."""
        return self._legal[0].copy()
