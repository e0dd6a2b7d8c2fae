"""Reference policies as env agents: every controller evaluated through the same interface."""

from __future__ import annotations

import numpy as np

from ca_env.core.geometry import NUM_ACTIONS
from ca_env.core.observe import categories_from_observation, legal_bits_from_mask
from ca_env.policies import Policy


def decision_to_actions(
    moves: np.ndarray, new_states: np.ndarray, current_states: np.ndarray, num_states: int
) -> np.ndarray:
    """A policy's (moves, new_states) -> env action indices (move + 9 * state when stateful)."""
    moves = np.asarray(moves, dtype=np.int64)
    if num_states == 1:
        return moves
    states = np.where(np.asarray(new_states) >= 0, new_states, current_states).astype(np.int64)
    return moves + NUM_ACTIONS * states


class PolicyAgent:
    """Callable ``observations dict -> actions dict`` driving a ParallelEnv with a Policy.

    The env observations are decoded back into neighbourhood categories and legal-move masks,
    so a rule set sees exactly what it would see in the simulator.
    """

    def __init__(self, policy: Policy, env, seed: int = 0) -> None:
        base = env.unwrapped
        if policy.radius > base.config.obs_range:
            raise ValueError(
                f"policy {policy.name} reads range {policy.radius}; the env observes range {base.config.obs_range}"
            )
        if policy.num_states > base.config.num_states:
            raise ValueError(
                f"policy {policy.name} uses {policy.num_states} states; the env has {base.config.num_states}"
            )
        self.policy = policy
        self.env = base
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: dict) -> dict:
        agents = list(observations)
        obs = np.stack([observations[a]["observation"] for a in agents])
        mask = np.stack([observations[a]["action_mask"] for a in agents])
        cats = categories_from_observation(obs, self.env.config.num_states)
        r_env, r_pol = self.env.config.obs_range, self.policy.radius
        cats = cats[:, r_env - r_pol : r_env + r_pol + 1, r_env - r_pol : r_env + r_pol + 1]
        decision = self.policy.act(cats, legal_bits_from_mask(mask), self.rng)
        idx = np.array([self.env._index[a] for a in agents])
        actions = decision_to_actions(
            decision.moves,
            decision.new_states,
            self.env.lattice.world.state[0, idx],
            self.env.config.num_states,
        )
        return dict(zip(agents, actions.tolist(), strict=True))


def run_episode(env, policy_or_actions_fn, seed: int | None = 0) -> dict[str, float | int]:
    """Play one whole episode of a ParallelEnv; return the final infos metrics plus the return.

    ``policy_or_actions_fn`` is a :class:`~ca_env.policies.Policy` (wrapped in a
    :class:`PolicyAgent`) or any callable ``observations -> actions``.
    """
    act = (
        PolicyAgent(policy_or_actions_fn, env, seed=seed or 0)
        if isinstance(policy_or_actions_fn, Policy)
        else policy_or_actions_fn
    )
    obs, infos = env.reset(seed=seed)
    agent = env.possible_agents[0]
    total = 0.0
    while env.agents:
        obs, rewards, _, _, infos = env.step(act(obs))
        total += rewards[agent]
    return {**infos[agent], "return": total}
