"""The paper's exact semantics as a PettingZoo AEC env: each module observes at its own turn."""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo import AECEnv

from ca_env.core import kernels as K
from ca_env.core.geometry import NUM_ACTIONS
from ca_env.envs.observe import observe_module
from ca_env.envs.parallel import InvalidActionError, LatticeAgents, _show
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
        n = self.lattice.world.modules
        self._wpos = np.empty((1, n, 3), dtype=np.int64)
        self._stack = np.empty(n, dtype=np.int64)
        self.rewards, self._cumulative_rewards, self.terminations, self.truncations, self.infos = (
            {},
            {},
            {},
            {},
            {},
        )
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

    def _begin_round(self) -> None:
        w = self.lattice.world
        self._order = K.draw_permutation(w.rng[0], w.modules)  # the simulator's round-robin draw
        self._turn = 0
        self._sum_x = int(w.stats[0, K.S_SUM_X])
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
        legal = observe_module(
            w.cells, w.pos, w.x0, w.y0, 0, i, cfg.obs_range, self.lattice.nbits, cfg.num_states, obs, mask
        )
        return obs, mask, int(legal)

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        n_actions = self.config.num_actions
        if np.ndim(action) != 0 or np.asarray(action).dtype.kind not in "iu":
            raise InvalidActionError(
                f"action {_show(action)} for agent {agent!r} is not an integer in 0..{n_actions - 1}"
            )
        a = int(action)
        if not 0 <= a < n_actions:
            raise InvalidActionError(
                f"action {_show(action)} for agent {agent!r} is outside Discrete({n_actions})"
            )
        w = self.lattice.world
        i = self._index[agent]
        self._cumulative_rewards[agent] = 0.0
        d = a % NUM_ACTIONS
        s = a // NUM_ACTIONS if self.config.num_states > 1 else -1
        if s == int(w.state[0, i]):
            s = -1
        legal = K.legal_mask(w.cells, 0, w.pos[0, i, 2], w.pos[0, i, 0] - w.x0[0], w.pos[0, i, 1] - w.y0)
        if not (legal >> d) & 1:
            self._round_illegal += 1
            d = 0
        if d != 0 or s >= 0:
            K.apply_move(w.cells, w.pos, w.state, w.stats, w.x0, w.y0, 0, i, d, s)
        self._turn += 1
        if self._turn == w.modules:
            self._end_round()
        else:
            self._clear_rewards()
            self.agent_selection = self.possible_agents[int(self._order[self._turn])]
        self._accumulate_rewards()

    def _end_round(self) -> None:
        lat, cfg = self.lattice, self.config
        w = lat.world
        K.end_of_round(
            w.cells, w.pos, w.state, w.x0, w.y0, w.stats, 0, w.tmap, w.terrain.x_min, w.terrain.y_min,
            w.radius_x, w.radius_y, cfg.check_connectivity, self._wpos, self._stack,
        )  # fmt: skip
        w.handle_growth()
        components = int(w.stats[0, K.S_COMPONENTS])
        reward = cfg.progress_weight * (int(w.stats[0, K.S_SUM_X]) - self._sum_x) / w.modules
        if cfg.split_penalty:
            reward -= cfg.split_penalty * (components - 1)
        lat.last_illegal[0] = self._round_illegal
        lat.illegal[0] += self._round_illegal
        self._round_illegal = 0
        terminated = cfg.terminate_on_split and components > 1
        truncated = int(w.stats[0, K.S_ROUNDS]) >= self.max_cycles and not terminated
        info = lat.metrics(0)
        for a in self.agents:
            self.rewards[a] = reward
            self.terminations[a] = terminated
            self.truncations[a] = truncated
            self.infos[a] = info
        self._begin_round()
