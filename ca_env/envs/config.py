"""Everything that defines an env variant: the kwargs of ``ca_env.make``, checked in one place."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ca_env.core.geometry import NUM_ACTIONS
from ca_env.core.local import SHIELDS
from ca_env.core.observe import num_channels
from ca_env.core.terrain import Terrain, parse_terrain
from ca_env.core.world import SUPPORTS, check_support, parse_shape

#: schedulers the env views support (the order in which a round's chosen actions run)
ENV_SCHEDULERS = ("round-robin",)
#: schedule: "round" (every module decides on the round's opening observations, moves run in a
#: random order, a move no longer legal at its turn is skipped); "turns" (the paper's: each module
#: decides at its own turn in a random round-robin; a step is a batch of turns far enough apart
#: to share one observation, so a round takes several steps); "spaced" (like "round", but in each
#: round only the modules whose (x mod 3, y mod 3) is a class drawn per world may move: no mover
#: sees another's change, so every round is one valid sequential schedule)
SCHEDULES = ("round", "turns", "spaced")
#: reward: "team" (every module gets its world's reward); "local" (plus progress_weight * (its own
#: eastward step - the team's mean step), zero-sum over the team, minus mover_split_penalty when
#: it tried a move in a round that ended split)
REWARDS = ("team", "local")
#: support: "none" (the paper's model: no gravity) or "ground" (a move that would leave no module
#: touching the floor or an obstacle is refused at execution, like a move that became illegal)
SUPPORT_RULES = tuple(SUPPORTS)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines an env variant (the kwargs of ``ca_env.make``)."""

    shape: str = "10x5"  # robot start block WxH or WxHxD (D stacked layers)
    terrain: str = "flat"  # terrain spec (ca_env.core.terrain), e.g. "step:x=20,h=3"
    scheduler: str = "round-robin"  # execution order of a round: fresh random permutation per world
    obs_range: int = 2  # Chebyshev range r of the observed Moore neighbourhood (2r+1 square)
    num_states: int = 1  # module states; >1 makes the action (move, new state): Discrete(9 * S)
    progress_weight: float = 1.0  # reward per cell of eastward centroid displacement
    split_penalty: float = 1.0  # reward -= split_penalty * (components - 1) after every round
    terminate_on_split: bool = False  # end the episode as soon as the robot is in several pieces
    check_connectivity: bool = True  # count components every round (needed by the two above)
    schedule: str = "round"  # who acts on which observation in a step: one of SCHEDULES
    shield: str = "none"  # "local": also mask moves that could split the robot (3x3 test)
    reward: str = "team"  # "team": every module gets its world's reward; "local": see REWARDS
    mover_split_penalty: float = (
        0.0  # reward="local": charged to each module that tried a move in a round ending split
    )
    width_penalty: float = 0.0  # reward -= progress_weight * width_penalty * growth of the robot's x extent
    support: str = "none"  # "ground": refuse moves that would leave the robot airborne (SUPPORT_RULES)

    def validated(self) -> EnvConfig:
        parse_shape(self.shape)
        if not isinstance(self.terrain, Terrain):
            parse_terrain(self.terrain)
        if self.scheduler not in ENV_SCHEDULERS:
            raise ValueError(
                f"scheduler {self.scheduler!r} is not supported by the envs (one of {ENV_SCHEDULERS})"
            )
        if not isinstance(self.obs_range, int | np.integer) or not 1 <= self.obs_range <= 8:
            raise ValueError(f"obs_range must be an int in 1..8, got {self.obs_range!r}")
        if not 1 <= self.num_states <= 4:
            raise ValueError(f"num_states must be in 1..4, got {self.num_states!r}")
        for name, value, choices in (
            ("schedule", self.schedule, SCHEDULES),
            ("shield", self.shield, SHIELDS),
            ("reward", self.reward, REWARDS),
        ):
            if value not in choices:
                raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
        check_support(self.support)
        for name in ("progress_weight", "split_penalty", "mover_split_penalty", "width_penalty"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.terminate_on_split and not self.check_connectivity:
            raise ValueError("terminate_on_split needs check_connectivity=True")
        return self

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS * self.num_states

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        side = 2 * self.obs_range + 1
        return (num_channels(self.num_states), side, side)
