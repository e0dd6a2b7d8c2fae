"""Terrain spec strings and map files: exact cells, canonical round trip, every error path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ca_env.core.terrain import Terrain, TerrainError, parse_terrain, terrain_spec_help

ALL_SPECS = [
    "flat",
    "step:x=20,h=3",
    "wall:x=20,h=6,w=2",
    "bumps:x=10,h=2,w=2,gap=6,n=5",
    "stairs:x=10,h=1,w=3,n=4",
    "pits:x=10,d=2,w=2,gap=6,n=3",
    "random:h=3,seed=1,x=10,length=60",
]


def cells(t: Terrain, pts: list[tuple[int, int]]) -> list[bool]:
    return [t.is_obstacle(x, y) for x, y in pts]


# -- each kind --------------------------------------------------------------------------------


def test_flat() -> None:
    t = parse_terrain("flat")
    assert t.spec == "flat"
    assert t.y_top == 0 and t.y_min <= -1
    assert cells(t, [(0, -1), (-1000, -1), (1000, -5), (0, 0), (50, 3)]) == [1, 1, 1, 0, 0]
    assert t.max_height_between(-100, 100) == 0


def test_step_rises_forever_east() -> None:
    t = parse_terrain("step:x=20,h=3")
    assert cells(t, [(19, 0), (20, 0), (20, 2), (20, 3), (10_000, 2), (10_000, 3)]) == [
        False,
        True,
        True,
        False,
        True,
        False,
    ]
    assert cells(t, [(-10_000, 0), (-10_000, -1)]) == [False, True]
    assert t.y_top == 3
    assert t.max_height_between(0, 20) == 0
    assert t.max_height_between(0, 21) == 3
    assert t.max_height_between(500, 600) == 3  # east of the map: the edge column repeats


def test_wall() -> None:
    t = parse_terrain("wall:x=20,h=6,w=2")
    assert cells(t, [(19, 0), (20, 0), (21, 5), (21, 6), (22, 0), (1000, 0)]) == [
        False,
        True,
        True,
        False,
        False,
        False,
    ]
    assert t.y_top == 6
    assert parse_terrain("wall:x=5,h=1").spec == "wall:x=5,h=1,w=1"


def test_bumps() -> None:
    t = parse_terrain("bumps:x=10,h=2,w=2,gap=6,n=5")
    # blocks at 10-11, 18-19, 26-27, 34-35, 42-43
    assert cells(t, [(10, 1), (11, 1), (12, 0), (17, 0), (18, 0), (42, 1), (43, 1), (44, 0)]) == [
        True,
        True,
        False,
        False,
        True,
        True,
        True,
        False,
    ]
    assert not t.is_obstacle(10, 2)
    assert not t.is_obstacle(50, 0) and not t.is_obstacle(100, 0)
    assert parse_terrain("bumps:x=3,h=1").spec == "bumps:x=3,h=1,w=1,gap=4,n=3"


def test_stairs_stay_at_top() -> None:
    t = parse_terrain("stairs:x=10,h=1,w=3,n=4")
    assert cells(t, [(9, 0), (10, 0), (12, 0), (12, 1), (13, 1), (13, 2), (21, 3), (21, 4)]) == [
        False,
        True,
        True,
        False,
        True,
        False,
        True,
        False,
    ]
    assert t.is_obstacle(5000, 3) and not t.is_obstacle(5000, 4)
    assert t.y_top == 4
    assert parse_terrain("stairs:x=2").spec == "stairs:x=2,h=1,w=3,n=3"


def test_pits() -> None:
    t = parse_terrain("pits:x=10,d=2,w=2,gap=6,n=3")
    # holes at 10-11, 18-19, 26-27, free at y=-1 and y=-2, solid at y=-3
    assert cells(t, [(9, -1), (10, -1), (11, -2), (11, -3), (12, -1), (18, -2), (27, -1)]) == [
        True,
        False,
        False,
        True,
        True,
        False,
        False,
    ]
    assert t.is_obstacle(28, -1) and t.is_obstacle(1000, -1) and not t.is_obstacle(10, 0)
    assert t.y_top == 0 and t.y_min <= -2
    assert parse_terrain("pits:x=4").spec == "pits:x=4,d=1,w=2,gap=6,n=1"


def test_random_reproducible_from_seed() -> None:
    t = parse_terrain("random:h=3,seed=1,x=10,length=60")
    heights = np.random.default_rng(1).integers(0, 4, size=60)
    xs = np.arange(10, 70)
    ys = np.arange(0, 5)
    got = t.obstacles(xs[None, :], ys[:, None])
    want = ys[:, None] < heights[None, :]
    assert np.array_equal(got, want)
    assert not t.obstacles(np.array([9, 70, 500]), np.array([0])).any()
    assert parse_terrain("random:h=3,seed=1,x=10,length=60") == t
    assert parse_terrain("random:h=3,seed=2,x=10,length=60") != t
    assert parse_terrain("random:h=2").spec == "random:h=2,seed=0,x=10,length=60"


@pytest.mark.parametrize("spec", ALL_SPECS)
def test_canonical_round_trip(spec: str) -> None:
    t = parse_terrain(spec)
    assert t.spec == spec  # these are written in canonical form already
    again = parse_terrain(t.spec)
    assert again == t and hash(again) == hash(t)
    assert t.y_min <= -1
    assert t.solid.dtype == bool and t.solid.ndim == 2


def test_canonical_reorders_and_fills_defaults() -> None:
    t = parse_terrain("  BUMPS: n=2 , h=1,x=4 ")
    assert t.spec == "bumps:x=4,h=1,w=1,gap=4,n=2"
    assert parse_terrain(t.spec) == t
    assert parse_terrain("flat:").spec == "flat"


def test_terrain_is_immutable() -> None:
    t = parse_terrain("step:x=3,h=1")
    with pytest.raises(ValueError):
        t.solid[0, 0] = False


@pytest.mark.parametrize("spec", [*ALL_SPECS, "wall:x=-7,h=2,w=3", "pits:x=-3,d=3"])
def test_fill_columns_matches_is_obstacle(spec: str) -> None:
    t = parse_terrain(spec)
    x0 = t.x_min - 5
    y0 = t.y_min - 3
    w = t.width + 10
    h = t.height + 6
    out = np.full((h, w), 7, dtype=np.uint8)
    t.fill_columns(out, x0, y0)
    want = np.array([[t.is_obstacle(x0 + c, y0 + r) for c in range(w)] for r in range(h)], dtype=np.uint8)
    assert np.array_equal(out, want)
    # and into a view (the simulator refills a slice of its window)
    grid = np.zeros((h, w + 4), dtype=np.uint8)
    t.fill_columns(grid[:, 2:5], x0 + 2, y0)
    assert np.array_equal(grid[:, 2:5], want[:, 2:5])
    assert not grid[:, :2].any() and not grid[:, 5:].any()


def test_obstacles_broadcasts() -> None:
    t = parse_terrain("step:x=2,h=1")
    got = t.obstacles(np.arange(0, 4), np.array([[-1], [0], [1]]))
    assert got.shape == (3, 4) and got.dtype == bool
    assert got.tolist() == [[True] * 4, [False, False, True, True], [False] * 4]
    assert t.obstacles(np.int64(5), np.int64(0)).shape == ()


def test_max_height_between() -> None:
    t = parse_terrain("wall:x=5,h=4,w=2")
    assert t.max_height_between(0, 5) == 0
    assert t.max_height_between(0, 6) == 4
    assert t.max_height_between(6, 7) == 4
    assert t.max_height_between(7, 100) == 0
    assert t.max_height_between(-100, -50) == 0
    assert t.max_height_between(6, 6) == 0


def test_help_mentions_every_kind() -> None:
    text = terrain_spec_help()
    assert "\n" not in text
    for kind in ["flat", "step", "wall", "bumps", "stairs", "pits", "random", "map"]:
        assert kind in text


# -- errors -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("hills:x=1", "'hills'"),
        ("step:x=1,h=2,q=3", "'q'"),
        ("step:x=1", "'h'"),
        ("wall:h=3", "'x'"),
        ("bumps:x=1", "'h'"),
        ("random:seed=3", "'h'"),
        ("step:x=1,h=two", "'h'"),
        ("step:x=1.5,h=2", "'x'"),
        ("step:x=1,h=-2", "'h'"),
        ("step:x=1,h=0", "'h'"),
        ("wall:x=1,h=2,w=0", "'w'"),
        ("bumps:x=1,h=2,gap=-1", "'gap'"),
        ("bumps:x=1,h=2,n=0", "'n'"),
        ("stairs:x=1,w=0", "'w'"),
        ("pits:x=1,d=0", "'d'"),
        ("pits:x=1,w=-3", "'w'"),
        ("random:h=-1", "'h'"),
        ("random:h=2,length=0", "'length'"),
        ("random:h=2,seed=-1", "'seed'"),
        ("step:x=1,h=2,h=3", "'h'"),
        ("step:x=1,h", "'h'"),
        ("step:x=1,,h=2", "empty"),
        ("step:x=1,h=99999999", "'h'"),
        ("flat:x=1", "'x'"),
        ("", "kind"),
    ],
)
def test_errors_name_the_key(spec: str, needle: str) -> None:
    with pytest.raises(TerrainError) as info:
        parse_terrain(spec)
    msg = str(info.value)
    assert needle in msg
    assert repr(spec) in msg
    assert "\n" not in msg
    assert isinstance(info.value, ValueError)


def test_error_names_value() -> None:
    with pytest.raises(TerrainError, match=r"'w'.*-3"):
        parse_terrain("pits:x=1,w=-3")
    with pytest.raises(TerrainError, match=r"'h'.*'two'"):
        parse_terrain("step:x=1,h=two")


# -- map files --------------------------------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "m.txt") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_map_default_origin(tmp_path: Path) -> None:
    p = write(tmp_path, "; a comment\n..O\n.OO\nOOO\n")
    t = parse_terrain(f"map:{p}")
    assert t.spec == f"map:{p}"
    assert t.x_min == 0 and t.y_min == -1
    # bottom row of the file is y = 0
    assert cells(t, [(0, 0), (0, 1), (1, 1), (2, 2), (1, 2), (0, 3), (0, -1)]) == [
        True,
        False,
        True,
        True,
        False,
        False,
        True,
    ]
    # edge columns repeat forever
    assert t.is_obstacle(-50, 0) and not t.is_obstacle(-50, 1)
    assert t.is_obstacle(50, 2) and not t.is_obstacle(50, 3)
    assert t.y_top == 3
    assert parse_terrain(t.spec) == t


def test_map_origin_header_and_pit(tmp_path: Path) -> None:
    text = "\n".join(
        [
            "; a pit 2 deep at x=2..3, with a block on the right",
            "origin: x=-1 y=-2",
            "",
            ".....#",
            "OOO..O   ",
            "#OO..#",
            "",
        ]
    )
    t = parse_terrain(f"map:{write(tmp_path, text)}")
    assert t.x_min == -1 and t.y_min == -2
    # bottom row is y = -2, top row is y = 0; columns x = -1..4
    assert cells(t, [(-1, -2), (0, -1), (1, -1), (2, -1), (3, -2), (2, -3), (4, 0), (3, 0)]) == [
        True,
        True,
        True,
        False,
        False,
        True,
        True,
        False,
    ]
    assert t.is_obstacle(100, 0) and not t.is_obstacle(100, 1)
    assert t.is_obstacle(-100, -1) and not t.is_obstacle(-100, 0)


def test_map_ragged_rows_pad_free(tmp_path: Path) -> None:
    p = write(tmp_path, "OOOO\nO\n")
    t = parse_terrain(f"map:{p}")
    assert cells(t, [(0, 0), (1, 0), (3, 0), (3, 1)]) == [True, False, False, True]


def test_map_above_ground_keeps_floor(tmp_path: Path) -> None:
    p = write(tmp_path, "origin: x=5 y=2\nO\n")
    t = parse_terrain(f"map:{p}")
    assert t.is_obstacle(5, 2) and not t.is_obstacle(5, 1) and not t.is_obstacle(5, 0)
    assert t.is_obstacle(5, -1) and t.is_obstacle(0, -1)


def test_map_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.txt"
    with pytest.raises(TerrainError, match="nope.txt.*not found"):
        parse_terrain(f"map:{missing}")

    bad = write(tmp_path, "; c\n..O\n.xO\n", "bad.txt")
    with pytest.raises(TerrainError) as info:
        parse_terrain(f"map:{bad}")
    msg = str(info.value)
    assert "bad.txt" in msg and "line 3" in msg and "column 2" in msg and "'x'" in msg

    empty = write(tmp_path, "; only comments\n\n", "empty.txt")
    with pytest.raises(TerrainError, match="empty.txt.*empty"):
        parse_terrain(f"map:{empty}")

    hdr = write(tmp_path, "origin: x=1\nOO\n", "hdr.txt")
    with pytest.raises(TerrainError, match="hdr.txt.*line 1"):
        parse_terrain(f"map:{hdr}")

    late = write(tmp_path, "OO\norigin: x=1 y=2\n", "late.txt")
    with pytest.raises(TerrainError, match="late.txt.*line 2"):
        parse_terrain(f"map:{late}")

    with pytest.raises(TerrainError, match="path"):
        parse_terrain("map:")
