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
* ``v2``: 38 tasks in two splits and seven families (:data:`FAMILIES`). The ``train`` split (16
  tasks of v1) is the only one ``train/``, ``train/evolve.py`` and ``ca-env search`` use by
  default; the ``test`` split (22 tasks none of them was tuned on: other robot sizes, new random
  fields, a new mixed course, pits and bumps at other widths and gaps, tall walls and steps, a
  family "arrive in shape") is the one the board's headline score is computed on. Scored by the
  v2 law (``scoring``): a run that splits or ends a round airborne fails.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ca_env.bench.scoring import SHAPE_ROUNDS
from ca_env.core.world import parse_shape

COURSES_DIR = Path(__file__).with_name("courses")
_MAP_PREFIX = "map:courses/"

ENV_LOCOMOTION = "ca_env/Locomotion-v0"
ENV_OBSTACLES = "ca_env/Obstacles-v0"
ENV_LAYERS = "ca_env/Layers-v0"

#: v2 task families: what a per-family score on the board answers
FAMILIES = {
    "flat": "flat ground, robots of 3x2 to 20x10",
    "obstacles": "bumps, steps, stairs, rough fields and mixed courses up to h-1 high",
    "tall": "walls and steps of height h and more (the 8-rule set deadlocks, the 22-rule set climbs)",
    "pits": "floor pits up to h-1 deep",
    "layers": "stacked layers (the paper's Fig. 4)",
    "large": "robots of 400 modules and more",
    "shape": f"arrive in shape: back to W-2..W+2 wide and H-1..H+1 high within {SHAPE_ROUNDS} rounds of passing",
}
#: v2 splits: searches and learners may tune on ``train``; the headline is computed on ``test``
SPLITS = ("train", "test")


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
    family: str = ""  # v2: one of FAMILIES ("" in v0/v1, whose hashes do not cover it)
    split: str = ""  # v2: "train" or "test" ("" in v0/v1)

    @property
    def obstacle(self) -> bool:
        """Whether the task has an obstacle to pass (``pass_x``)."""
        return self.pass_x is not None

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
        if self.split:  # v2 on: what a task is for is part of what defines it
            d["family"] = self.family
            d["split"] = self.split
        spec = self.terrain_spec
        if spec.startswith(_MAP_PREFIX):
            text = (COURSES_DIR / spec[len(_MAP_PREFIX) :]).read_bytes()
            d["map_sha256"] = hashlib.sha256(text).hexdigest()
        return d


@dataclass(frozen=True)
class Suite:
    version: str
    tasks: tuple[Task, ...]

    @property
    def has_splits(self) -> bool:
        """v2 on: tasks carry a split and a family, and the v2 score applies."""
        return any(t.split for t in self.tasks)

    def split(self, name: str) -> tuple[Task, ...]:
        """The tasks of one split (every task for a suite without splits)."""
        if name not in SPLITS:
            raise KeyError(f"unknown split {name!r} (splits: {', '.join(SPLITS)})")
        if not self.has_splits:
            return self.tasks
        return tuple(t for t in self.tasks if t.split == name)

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


def _suite_v2() -> Suite:
    """16 tasks of v1 as the ``train`` split, 22 held-out tasks as the ``test`` split."""
    v1 = _suite_v1()
    train_families = {
        "flat-3x2": "flat",
        "flat-6x3": "flat",
        "flat-10x5": "flat",
        "flat-20x10": "flat",
        "bumps-h1": "obstacles",
        "bumps-h2": "obstacles",
        "bumps-h3": "obstacles",
        "bumps-h4": "obstacles",
        "rough-h4": "obstacles",
        "mixed": "obstacles",
        "stairs-h1": "obstacles",
        "wall-h5": "tall",
        "wall-h10": "tall",
        "pits-d2": "pits",
        "layers-10x5x5": "layers",
        "layers-10x5x5-bumps": "layers",
    }
    seeds = tuple(range(SEEDS_V1))
    train = [
        dataclasses.replace(v1.task(name), family=family, split="train")
        for name, family in train_families.items()
    ]

    def held_out(
        family: str, name: str, env_id: str, shape: str, terrain: str, rounds: int, pass_x, text: str
    ) -> Task:
        task = make_task(name, env_id, shape, terrain, rounds, pass_x, text, seeds=seeds)
        return dataclasses.replace(task, family=family, split="test")

    obs, lay, flat = ENV_OBSTACLES, ENV_LAYERS, ENV_LOCOMOTION
    test = [
        held_out("flat", "flat-4x3", flat, "4x3", "flat", 1000, None, "a small robot of a size no v1 task has"),
        held_out("flat", "flat-8x4", flat, "8x4", "flat", 1000, None, "8x4 on flat ground"),
        held_out("flat", "flat-15x6", flat, "15x6", "flat", 1000, None, "a wide robot of 90 modules"),
        held_out("obstacles", "bumps-8x4-h3-w3", obs, "8x4", "bumps:x=10,h=3,w=3,gap=10,n=2", 2500, 26,
                 "two wide bumps of height h-1 = 3, 10 apart"),
        held_out("obstacles", "bumps-12x6-h5-w1", obs, "12x6", "bumps:x=14,h=5,w=1,gap=5,n=3", 3000, 27,
                 "three thin bumps of height h-1 = 5, 5 apart"),
        held_out("obstacles", "stairs-8x4-h1", obs, "8x4", "stairs:x=10,h=1,w=2,n=3", 2000, 16,
                 "3 stairs of rise 1, 2 deep"),
        held_out("obstacles", "rough-6x4-h3", obs, "6x4", "random:h=3,seed=7,x=8,length=30", 3000, 38,
                 "30 columns of random height 0-3 (a field no v1 task has)"),
        held_out("obstacles", "rough-10x5-h4-s11", obs, "10x5", "random:h=4,seed=11,x=12,length=30", 3000, 42,
                 "30 columns of random height 0-4, another seed than v1's"),
        held_out("obstacles", "mixed-v2", obs, "8x4", _MAP_PREFIX + "mixed-v2.map", 4000, 56,
                 "pit, thin bump, steps up and a drop, shallow pit, bump (courses/mixed-v2.map)"),
        held_out("tall", "wall-6x4-h4", obs, "6x4", "wall:x=8,h=4,w=2", 2000, 10, "a wall of height h = 4"),
        held_out("tall", "wall-8x4-h8", obs, "8x4", "wall:x=10,h=8,w=2", 3000, 12, "a wall of height 2h = 8"),
        held_out("tall", "step-6x3-h9", obs, "6x3", "step:x=8,h=9", 3000, 8, "a step of height 3h = 9"),
        held_out("pits", "pits-8x4-d3-w3", obs, "8x4", "pits:x=10,d=3,w=3,gap=8,n=2", 2500, 24,
                 "two pits 3 wide and h-1 = 3 deep"),
        held_out("pits", "pits-6x3-d2-w1", obs, "6x3", "pits:x=8,d=2,w=1,gap=5,n=3", 2000, 21,
                 "three thin pits of depth h-1 = 2, 5 apart"),
        held_out("pits", "pits-12x6-d5-w2", obs, "12x6", "pits:x=14,d=5,w=2,gap=10,n=2", 3000, 28,
                 "two pits of depth h-1 = 5"),
        held_out("layers", "layers-6x4x3-rough", lay, "6x4x3", "random:h=2,seed=3,x=8,length=20", 2500, 28,
                 "3 stacked layers over a random field of height 0-2"),
        held_out("layers", "layers-8x4x4-pits", lay, "8x4x4", "pits:x=10,d=2,w=2,gap=8,n=2", 2500, 22,
                 "4 stacked layers over pits of depth 2"),
        held_out("large", "flat-36x12", flat, "36x12", "flat", 1000, None, "432 modules on flat ground"),
        held_out("large", "bumps-36x12-h6", obs, "36x12", "bumps:x=38,h=6,w=3,gap=8,n=1", 3500, 41,
                 "a bump of height 6 for a 432-module robot (height 12)"),
        held_out("shape", "shape-6x4-wall8", obs, "6x4", "wall:x=8,h=8,w=2", 4000, 10,
                 "over a wall of height 2h = 8, then back in shape"),
        held_out("shape", "shape-10x5-bump4", obs, "10x5", "bumps:x=12,h=4,w=3,gap=8,n=1", 3000, 15,
                 "over a bump of height h-1 = 4, then back in shape"),
        held_out("shape", "shape-8x4-step3", obs, "8x4", "step:x=10,h=3", 3000, 10,
                 "up a step of height h-1 = 3, then back in shape"),
    ]  # fmt: skip
    return Suite("v2", tuple(train + test))


#: suite version -> Suite. Never edit a released suite: add the next version.
SUITES: dict[str, Suite] = {"v0": _suite_v0(), "v1": _suite_v1(), "v2": _suite_v2()}
#: the suite ``ca-env bench`` and ``make run`` use unless told otherwise
DEFAULT_SUITE = "v2"


def get_suite(version: str) -> Suite:
    try:
        return SUITES[version]
    except KeyError:
        raise KeyError(f"unknown suite {version!r} (suites: {', '.join(SUITES)})") from None
