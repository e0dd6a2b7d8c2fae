"""The paper's exact semantics as a PettingZoo AEC env: each module observes at its own turn."""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo import AECEnv
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from ca_env.core import kernels as K
from ca_env.core.geometry import NUM_ACTIONS
from ca_env.core.local import neighbourhoods, safe_move_masks
from ca_env.core.observe import observe_module
from ca_env.envs.parallel import InvalidActionError, LatticeAgents, show_value
from ca_env.envs.rendering import RENDER_MODES


class RoundRobinAECEnv(LatticeAgents, AECEnv):
    """Lattice locomotion with the paper's scheduling: one module acts at a time, seeing the
    lattice as the modules before it in the round left it.

    ## Description

    The same robot, terrain, spaces, rewards and episode ends as
    :class:`ca_env.envs.parallel.LatticeParallelEnv`, but ``agent_selection`` follows the
    scheduler: at the start of every round a fresh random permutation of the modules is drawn
    from the world's stream (the draw the compiled simulator makes), and each module in turn
    observes its neighbourhood *now* and acts at once. A round is one cycle of N turns.
    Driven by ``RulePolicy("five")`` this reproduces ``Simulator("five")`` for the same seed.

    ## Action Space

    ``Discrete(9 * num_states)`` as in the ParallelEnv. A masked-out action (illegal at the
    module's own turn) is executed as "stay" and counted in ``infos["illegal_actions"]``; an
    action outside the space raises :class:`~ca_env.envs.parallel.InvalidActionError`.

    ## Observation Space

    ``Dict(observation=Box(0, 1, (C, 2r+1, 2r+1), int8), action_mask=Box(0, 1, (9S,), int8))``,
    computed when ``observe(agent)`` is called.

    ## Rewards

    The team reward of the round (eastward centroid progress minus ``split_penalty`` per extra
    component) is given to every agent when the round's last module has acted.

    ## Episode End

    Truncation after ``max_cycles`` rounds; termination on a split with ``terminate_on_split``.

    ## Arguments

    As :class:`ca_env.envs.parallel.LatticeParallelEnv`.

    ## Version History

    * v0: initial version.

    ## Example

    >>> import ca_env
    >>> env = ca_env.make_aec("ca_env/Locomotion-v0", shape="3x2", max_cycles=2)
    >>> env.reset(seed=0)
    >>> turns = 0
    >>> for agent in env.agent_iter():
    ...     obs, reward, terminated, truncated, info = env.last()
    ...     env.step(None if terminated or truncated else 0)
    ...     turns += 1
    >>> turns  # 2 rounds of 6 turns, then one final step per agent
    18
    """

    metadata = {
        "name": "ca_env_lattice_aec_v0",
        "render_modes": RENDER_MODES,
        "render_fps": 10,
        "is_parallelizable": False,
    }

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        """Arguments as :class:`LatticeAgents` (listed under ## Arguments)."""
        AECEnv.__init__(self)
        LatticeAgents.__init__(self, *args, **kwargs)
        if self.config.schedule == "spaced":
            raise ValueError(
                "schedule='spaced' restricts whole rounds; the AEC view plays turns (use the ParallelEnv)"
            )
        n = self.lattice.world.modules
        self._wpos = np.empty((1, n, 3), dtype=np.int64)
        self._stack = np.empty(n, dtype=np.int64)
        self.rewards: dict[str, float] = {}
        self._cumulative_rewards: dict[str, float] = {}
        self.terminations: dict[str, bool] = {}
        self.truncations: dict[str, bool] = {}
        self.infos: dict[str, dict[str, Any]] = {}
        self.agent_selection = self.possible_agents[0]

    # ----------------------------------------------------------------- API
    def reset(self, seed: int | None = None, options: dict | None = None) -> None:
        self.lattice.reset(self._seeds.next(seed))
        self.agents = self.possible_agents[:]
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        info = self.lattice.metrics(0)
        self.infos = {a: info for a in self.agents}
        self._round_illegal = 0
        self._skip_agent_selection = None
        self._begin_round()
        self._painter.new_episode()
        self._render_human()

    def _begin_round(self) -> None:
        w = self.lattice.world
        self._order = K.draw_permutation(w.rng[0], w.modules)  # the simulator's round-robin draw
        self._turn = 0
        self._sum_x = w.stats[:1, K.S_SUM_X].copy()
        self._x_before = w.pos[:, :, 0].copy()
        self._tried = np.zeros((1, w.modules), dtype=bool)
        self.agent_selection = self.possible_agents[int(self._order[0])]

    def observe(self, agent: str) -> dict[str, np.ndarray]:
        obs, mask, _ = self._observe(self._agent_index(agent))
        return {"observation": obs, "action_mask": mask}

    def _agent_index(self, agent: str) -> int:
        try:
            return self._index[agent]
        except KeyError:
            raise InvalidActionError(f"unknown agent {agent!r}") from None

    def _observe(self, i: int) -> tuple[np.ndarray, np.ndarray, int]:
        w, cfg = self.lattice.world, self.config
        obs = np.empty(cfg.obs_shape, dtype=np.int8)
        mask = np.empty(cfg.num_actions, dtype=np.int8)
        legal = int(
            observe_module(
                w.cells, w.pos, w.x0, w.y0, 0, i, cfg.obs_range, self.lattice.nbits, cfg.num_states, obs, mask
            )
        )
        if cfg.shield == "local":
            legal &= int(safe_move_masks(neighbourhoods(w, np.zeros(1, np.int64), np.array([i]), 1))[0])
            mask[:] = np.tile((legal >> np.arange(NUM_ACTIONS)) & 1, cfg.num_states)
        return obs, mask, legal

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        n_actions = self.config.num_actions
        if np.ndim(action) != 0 or np.asarray(action).dtype.kind not in "iu":
            raise InvalidActionError(
                f"action {show_value(action)} for agent {agent!r} is not an integer in 0..{n_actions - 1}"
            )
        a = int(action)
        if not 0 <= a < n_actions:
            raise InvalidActionError(
                f"action {show_value(action)} for agent {agent!r} is outside Discrete({n_actions})"
            )
        w = self.lattice.world
        i = self._index[agent]
        self._cumulative_rewards[agent] = 0.0
        d = a % NUM_ACTIONS
        s = a // NUM_ACTIONS if self.config.num_states > 1 else -1
        if s == int(w.state[0, i]):
            s = -1
        _, _, legal = self._observe(i)
        self._tried[0, i] = d != 0 and bool((legal >> d) & 1)
        if not (legal >> d) & 1:
            self._round_illegal += 1
            d = 0
        if (d != 0 or s >= 0) and not K.apply_move(w.cells, w.pos, w.state, w.stats, w.x0, w.y0, 0, i, d, s):
            if s >= 0:  # the support rule refused the move: the state change still applies
                K.apply_move(w.cells, w.pos, w.state, w.stats, w.x0, w.y0, 0, i, 0, s)
        self._turn += 1
        if self._turn == w.modules:
            self._end_round()
        else:
            self._clear_rewards()
            self.agent_selection = self.possible_agents[int(self._order[self._turn])]
        self._accumulate_rewards()
        self._render_human()

    def _end_round(self) -> None:
        lat, cfg = self.lattice, self.config
        w = lat.world
        K.end_of_round(
            w.cells, w.pos, w.state, w.x0, w.y0, w.stats, 0, w.tmap, w.terrain.x_min, w.terrain.y_min,
            w.radius_x, w.radius_y, cfg.check_connectivity, self._wpos, self._stack,
        )  # fmt: skip
        w.handle_growth()
        shaped = cfg.reward == "local" or cfg.width_penalty
        rewards, terms = lat.outcome(
            self._sum_x, self._x_before if shaped else None, self._tried, np.ones(1, dtype=bool)
        )
        lat.last_illegal[0] = self._round_illegal
        lat.illegal[0] += self._round_illegal
        self._round_illegal = 0
        terminated = bool(terms[0])
        truncated = int(w.stats[0, K.S_ROUNDS]) >= self.max_cycles and not terminated
        info = lat.metrics(0)
        for a in self.agents:
            self.rewards[a] = float(rewards[0, self._index[a]])
            self.terminations[a] = terminated
            self.truncations[a] = truncated
            self.infos[a] = info
        self._begin_round()


def order_enforced_aec(**kwargs: Any) -> OrderEnforcingWrapper:
    """A :class:`RoundRobinAECEnv` in PettingZoo's order-enforcing wrapper (what ``make_aec`` and
    ``pettingzoo.make("aec", ...)`` return): using it before ``reset()`` is a clear error
    ("reset() needs to be called before step") instead of a bare ``KeyError``; attributes such
    as ``lattice`` reach the env through the wrapper, ``.unwrapped`` is the env itself."""
    return OrderEnforcingWrapper(RoundRobinAECEnv(**kwargs))
