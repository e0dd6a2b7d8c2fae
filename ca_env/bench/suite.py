"""Versioned benchmark suites: each task is an env id plus fixed kwargs and fixed seeds.

A task is data (Jumanji/Gymnasium style): the env id it stands for, the kwargs that env takes
(``shape``, ``terrain`` spec, ``scheduler``, ``max_cycles`` = the rounds played), the seeds every policy is scored on, and the two
numbers the score needs (``pass_x``: the column the whole robot must reach for an obstacle to
count as passed; ``v_ref``: the reference speed ``1 / (3h + 1)`` of a caterpillar of that height).

Changing any task changes the suite's hash (:func:`suite_hash`); the rule is then to add a new
suite version (``v1``) rather than edit ``v0``: the results database refuses to mix rows of one
version whose task hashes differ.

Version history:
* ``v0``: 14 tasks: flat ground at 4 sizes, bumps of heights 1-4 and walls of heights 5 and 10
  for a 10x5 robot, rough terrain, a mixed course, 5 stacked layers flat and over bumps.
  3 seeds a task: too few to tell a policy's skill from its luck (kept readable and reproducible).
* ``v1``: 25 tasks: every task of v0, plus robots of 800 and 1000 modules (flat 40x20 and 50x20,
  bumps of height 10 for 40x20), stairs of rise 1 and 2, pits of depth 1 to h-1, and two more
  layered tasks (3 layers of 6x3, 5 layers of 10x5 over pits). 10 seeds a task, the same for
  every task so that each weighs the same in the interquartile mean (``scoring``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ca_env.core.world import parse_shape

COURSES_DIR = Path(__file__).with_name("courses")
_MAP_PREFIX = "map:courses/"

ENV_LOCOMOTION = "ca_env/Locomotion-v0"
ENV_OBSTACLES = "ca_env/Obstacles-v0"
ENV_LAYERS = "ca_env/Layers-v0"


@dataclass(frozen=True)
class Task:
    """One benchmark task: an environment configuration, its seeds and its scoring constants."""

    name: str
    env_id: str
    kwargs: dict[str, Any]  # the env's kwargs: shape, terrain spec, scheduler, max_cycles (= rounds)
    seeds: tuple[int, ...]
    pass_x: int | None  # obstacle passed once every module has x >= pass_x; None: no obstacle
    v_ref: float  # reference velocity for normalising (caterpillar speed 1/(3h+1))
    description: str = field(default="", compare=False)

    @property
    def shape(self) -> str:
        return str(self.kwargs["shape"])

    @property
    def rounds(self) -> int:
        return int(self.kwargs["max_cycles"])

    @property
    def terrain_spec(self) -> str:
        """The terrain spec as stored (course maps relative to the package)."""
        return str(self.kwargs["terrain"])

    def resolved_terrain(self) -> str:
        """A spec ``parse_terrain`` can read here: course maps become absolute paths."""
        spec = self.terrain_spec
        if spec.startswith(_MAP_PREFIX):
            return "map:" + str(COURSES_DIR / spec[len(_MAP_PREFIX) :])
        return spec

    def env_kwargs(self) -> dict[str, Any]:
        """kwargs for ``ca_env.make(self.env_id, **kwargs)``: the task as an environment."""
        return {**self.kwargs, "terrain": self.resolved_terrain()}

    def definition(self) -> dict[str, Any]:
        """Everything that defines the task (what the suite hash covers)."""
        d: dict[str, Any] = {
            "name": self.name,
            "env_id": self.env_id,
            "kwargs": self.kwargs,
            "seeds": list(self.seeds),
            "pass_x": self.pass_x,
            "v_ref": round(self.v_ref, 12),
        }
        spec = self.terrain_spec
        if spec.startswith(_MAP_PREFIX):
            text = (COURSES_DIR / spec[len(_MAP_PREFIX) :]).read_bytes()
            d["map_sha256"] = hashlib.sha256(text).hexdigest()
        return d


@dataclass(frozen=True)
class Suite:
    version: str
    tasks: tuple[Task, ...]

    def task(self, name: str) -> Task:
        for t in self.tasks:
            if t.name == name:
                return t
        known = ", ".join(t.name for t in self.tasks)
        raise KeyError(f"suite {self.version} has no task {name!r} (tasks: {known})")

    @property
    def hash(self) -> str:
        return suite_hash(self)


def suite_hash(suite: Suite) -> str:
    """16 hex digits of SHA-256 over the canonical JSON of every task definition."""
    blob = json.dumps([t.definition() for t in suite.tasks], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(f"{suite.version}\n{blob}".encode()).hexdigest()[:16]


def caterpillar_speed(shape: str) -> float:
    """``1 / (3h + 1)``: the 5-rule set's speed on wide flat arrays of height h (rules.md)."""
    return 1.0 / (3 * parse_shape(shape).height + 1)


def make_task(
    name: str,
    env_id: str,
    shape: str,
    terrain: str,
    rounds: int,
    pass_x: int | None,
    description: str,
    seeds: tuple[int, ...] = (0, 1, 2),
) -> Task:
    """A task on ``env_id`` with this robot, terrain and rounds (round-robin, v_ref 1/(3h+1))."""
    return Task(
        name=name,
        env_id=env_id,
        kwargs={"shape": shape, "terrain": terrain, "scheduler": "round-robin", "max_cycles": rounds},
        seeds=seeds,
        pass_x=pass_x,
        v_ref=caterpillar_speed(shape),
        description=description,
    )


def _suite_v0() -> Suite:
    tasks = [
        make_task("flat-3x2", ENV_LOCOMOTION, "3x2", "flat", 1000, None, "smallest robot the rules allow"),
        make_task("flat-6x3", ENV_LOCOMOTION, "6x3", "flat", 1000, None, "small robot"),
        make_task("flat-10x5", ENV_LOCOMOTION, "10x5", "flat", 1000, None, "the paper's robot"),
        make_task("flat-20x10", ENV_LOCOMOTION, "20x10", "flat", 1000, None, "large robot"),
    ]
    # bumps of height 1 .. h-1 for a 10x5 robot: two blocks 2 wide, 8 apart; passed at x = 24
    for h in range(1, 5):
        tasks.append(
            make_task(
                f"bumps-h{h}",
                ENV_OBSTACLES,
                "10x5",
                f"bumps:x=12,h={h},w=2,gap=8,n=2",
                2000,
                24,
                f"two bumps of height {h} (robot height 5)",
            )
        )
    for h in (5, 10):
        tasks.append(
            make_task(
                f"wall-h{h}",
                ENV_OBSTACLES,
                "10x5",
                f"wall:x=12,h={h},w=2",
                2000,
                14,
                f"a wall of height {h} (robot height 5)",
            )
        )
    tasks += [
        make_task(
            "rough-h4",
            ENV_OBSTACLES,
            "10x5",
            "random:h=4,seed=0,x=12,length=30",
            3000,
            42,
            "30 columns of random height 0-4",
        ),
        make_task(
            "mixed",
            ENV_OBSTACLES,
            "10x5",
            _MAP_PREFIX + "mixed-v0.map",
            3000,
            41,
            "bump, pit, stairs and drop, spike (courses/mixed-v0.map)",
        ),
        make_task(
            "layers-10x5x5", ENV_LAYERS, "10x5x5", "flat", 1000, None, "5 stacked layers (paper Fig. 4)"
        ),
        make_task(
            "layers-10x5x5-bumps",
            ENV_LAYERS,
            "10x5x5",
            "bumps:x=12,h=2,w=2,gap=8,n=2",
            2000,
            24,
            "5 stacked layers over bumps of height 2",
        ),
    ]
    return Suite("v0", tuple(tasks))


#: seeds of every v1 task: one number for all, so a policy's runs form a (seeds, tasks) matrix and
#: every task weighs the same in the interquartile mean (``scoring``)
SEEDS_V1 = 10


def _suite_v1() -> Suite:
    """v0's tasks with 10+ seeds, plus bigger robots, stairs, pits up to h-1 and more layers."""

    def seeds_for(task: Task) -> tuple[int, ...]:
        return tuple(range(SEEDS_V1))

    v0 = [dataclasses.replace(t, seeds=seeds_for(t)) for t in _suite_v0().tasks]
    new = [
        make_task("flat-40x20", ENV_LOCOMOTION, "40x20", "flat", 1000, None, "800 modules"),
        make_task("flat-50x20", ENV_LOCOMOTION, "50x20", "flat", 1000, None, "1000 modules"),
        make_task(
            "bumps-40x20-h10",
            ENV_OBSTACLES,
            "40x20",
            "bumps:x=42,h=10,w=2,gap=8,n=1",
            3500,
            44,
            "a bump of height 10 for an 800-module robot (height 20)",
        ),
    ]
    for h, n in ((1, 4), (2, 2)):  # up to h-1 = 4 in all, the 8-rule set's reach
        new.append(
            make_task(
                f"stairs-h{h}",
                ENV_OBSTACLES,
                "10x5",
                f"stairs:x=12,h={h},w=3,n={n}",
                2000,
                12 + 3 * n,
                f"{n} stairs of rise {h}, 3 deep; the robot ends on the top landing",
            )
        )
    for d in range(1, 5):  # depth 1 .. h-1 for a 10x5 robot
        new.append(
            make_task(
                f"pits-d{d}",
                ENV_OBSTACLES,
                "10x5",
                f"pits:x=12,d={d},w=2,gap=8,n=2",
                2000,
                24,
                f"two pits of depth {d}, 2 wide (robot height 5)",
            )
        )
    new += [
        make_task("layers-6x3x3", ENV_LAYERS, "6x3x3", "flat", 1000, None, "3 stacked layers of 6x3"),
        make_task(
            "layers-10x5x5-pits",
            ENV_LAYERS,
            "10x5x5",
            "pits:x=12,d=2,w=2,gap=8,n=2",
            2000,
            24,
            "5 stacked layers over pits of depth 2",
        ),
    ]
    return Suite("v1", tuple(v0 + [dataclasses.replace(t, seeds=seeds_for(t)) for t in new]))


#: suite version -> Suite. Never edit a released suite: add the next version.
SUITES: dict[str, Suite] = {"v0": _suite_v0(), "v1": _suite_v1()}
#: the suite ``ca-env bench`` and ``make run`` use unless told otherwise
DEFAULT_SUITE = "v1"


def get_suite(version: str) -> Suite:
    try:
        return SUITES[version]
    except KeyError:
        raise KeyError(f"unknown suite {version!r} (suites: {', '.join(SUITES)})") from None
