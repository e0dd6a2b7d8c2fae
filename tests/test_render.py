"""Rendering: exact ASCII, RGB shapes and colours, multi-layer panels, GIF round trip."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from ca_env.core.render import (
    COLOR_FLOOR,
    COLOR_FREE,
    COLOR_GAP,
    COLOR_MODULE,
    COLOR_MODULE_ACTIVE,
    COLOR_OBSTACLE,
    frame_ranges,
    render_ascii,
    render_rgb,
    save_gif,
)
from ca_env.core.terrain import parse_terrain

FLAT = parse_terrain("flat")


def block(w: int, h: int, d: int = 1) -> np.ndarray:
    """Positions of the initial W x H x D block, in module-id order (id = z*W*H + y*W + x)."""
    z, y, x = np.meshgrid(np.arange(d), np.arange(h), np.arange(w), indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def test_ascii_exact_tiny() -> None:
    t = parse_terrain("step:x=3,h=1")
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]])
    st = np.array([0, 1, 0], dtype=np.uint8)
    got = render_ascii(pos, st, t, x_range=(0, 5), y_range=(-1, 3))
    assert got == "\n".join(
        [
            ".....",
            ".#...",
            "#A.OO",
            "OOOOO",
        ]
    )


def test_ascii_default_ranges() -> None:
    pos = block(2, 1)
    got = render_ascii(pos, np.zeros(2, np.uint8), FLAT)
    rows = got.split("\n")
    # margin 2 around x 0..1 -> 6 columns; y from -2 (margin) up to 2 (margin) -> 5 rows
    assert rows == ["......", "......", "..##..", "OOOOOO", "OOOOOO"]


def test_ascii_default_includes_tall_terrain() -> None:
    t = parse_terrain("wall:x=3,h=6")
    rows = render_ascii(np.array([[0, 0, 0]]), np.zeros(1, np.uint8), t).split("\n")
    # x range -2..2+... covers the wall column x=3 (margin 2 around x=0 reaches x=2 only)
    assert len(rows[0]) == 5
    t2 = parse_terrain("wall:x=2,h=6")
    rows2 = render_ascii(np.array([[0, 0, 0]]), np.zeros(1, np.uint8), t2).split("\n")
    assert len(rows2) >= 6 + 2  # wall (6) + floor (2 rows), all visible
    assert rows2[-1 - 2 - 5][4] == "O"  # top cell of the wall, y = 5, column x = 2


def test_ascii_layers() -> None:
    pos = np.array([[0, 0, 0], [0, 0, 1]])
    st = np.array([1, 0], dtype=np.uint8)
    got = render_ascii(pos, st, FLAT, x_range=(0, 2), y_range=(-1, 1))
    assert got == "z=0\nA.\nOO\n\nz=1\n#.\nOO"


def test_ascii_pit_drawn_free() -> None:
    t = parse_terrain("pits:x=1,d=1,w=1")
    got = render_ascii(np.zeros((0, 3), np.int64), np.zeros(0, np.uint8), t, (0, 3), (-2, 0))
    assert got == "O.O\nOOO"


def test_rgb_shape_and_colours() -> None:
    t = parse_terrain("wall:x=3,h=2")
    pos = np.array([[0, 0, 0], [1, 0, 0]])
    st = np.array([0, 1], dtype=np.uint8)
    px = 6
    img = render_rgb(pos, st, t, cell_px=px, x_range=(0, 5), y_range=(-1, 3))
    assert img.shape == (4 * px, 5 * px, 3) and img.dtype == np.uint8

    def at(x: int, y: int) -> tuple[int, ...]:
        r = (3 - 1 - y) * px + px // 2  # top row is y = 2
        c = x * px + px // 2
        return tuple(int(v) for v in img[r, c])

    assert at(0, 0) == COLOR_MODULE
    assert at(1, 0) == COLOR_MODULE_ACTIVE
    assert at(3, 0) == COLOR_OBSTACLE and at(3, 1) == COLOR_OBSTACLE
    assert at(0, -1) == COLOR_FLOOR
    assert at(2, 0) == COLOR_FREE and at(3, 2) == COLOR_FREE
    assert len({COLOR_MODULE, COLOR_MODULE_ACTIVE, COLOR_OBSTACLE, COLOR_FLOOR, COLOR_FREE}) == 5
    # grid line: first pixel row of a free cell is darker than its centre
    assert tuple(int(v) for v in img[0, px // 2]) != COLOR_FREE
    assert img[0, px // 2].sum() < img[px // 2, px // 2].sum()


def test_rgb_small_cells_no_grid() -> None:
    img = render_rgb(block(1, 1), np.zeros(1, np.uint8), FLAT, cell_px=1, x_range=(0, 2), y_range=(-1, 1))
    assert img.shape == (2, 2, 3)
    assert img[0, 0].tolist() == list(COLOR_MODULE)
    assert img[0, 1].tolist() == list(COLOR_FREE)
    assert img[1, 0].tolist() == list(COLOR_FLOOR)


def test_rgb_default_matches_ascii_extent() -> None:
    pos = block(3, 2)
    st = np.zeros(len(pos), np.uint8)
    rows = render_ascii(pos, st, FLAT).split("\n")
    img = render_rgb(pos, st, FLAT, cell_px=4)
    assert img.shape == (len(rows) * 4, len(rows[0]) * 4, 3)


def test_rgb_layers_stacked_with_gap() -> None:
    pos = block(2, 1, 3)
    st = np.zeros(len(pos), np.uint8)
    st[pos[:, 2] == 2] = 1
    px = 4
    xr, yr = (0, 2), (-1, 1)
    img = render_rgb(pos, st, FLAT, cell_px=px, x_range=xr, y_range=yr)
    panel_h = 2 * px
    gap = px
    assert img.shape == (3 * panel_h + 2 * gap, 2 * px, 3)
    for k in range(3):
        top = k * (panel_h + gap)
        centre = tuple(int(v) for v in img[top + px // 2, px // 2])  # module (0, 0, k)
        assert centre == (COLOR_MODULE_ACTIVE if k == 2 else COLOR_MODULE)
        if k < 2:
            assert (img[top + panel_h : top + panel_h + gap] == COLOR_GAP).all()
    single = render_rgb(pos[pos[:, 2] == 0], st[pos[:, 2] == 0], FLAT, px, xr, yr)
    assert np.array_equal(img[:panel_h], single)


def test_frame_ranges_cover_every_frame() -> None:
    t = parse_terrain("step:x=8,h=2")
    traj = [block(2, 2), block(2, 2) + np.array([5, 0, 0]), block(1, 1) + np.array([0, 4, 0])]
    (x0, x1), (y0, y1) = frame_ranges(traj, t)
    assert (x0, x1) == (-2, 9)
    assert y0 == -2 and y1 == 7
    frames = [render_rgb(p, np.zeros(len(p), np.uint8), t, 2, (x0, x1), (y0, y1)) for p in traj]
    assert len({f.shape for f in frames}) == 1
    # the step column x=8 is in range, so its top must fit
    (_, _), (_, y1b) = frame_ranges([block(1, 1) + np.array([6, 0, 0])], t)
    assert y1b >= 3


def test_save_gif_round_trip(tmp_path: Path) -> None:
    traj = [block(2, 1) + np.array([i, 0, 0]) for i in range(4)]
    t = parse_terrain("flat")
    xr, yr = frame_ranges(traj, t)
    frames = [render_rgb(p, np.array([i % 2, 0], np.uint8), t, 4, xr, yr) for i, p in enumerate(traj)]
    path = tmp_path / "run.gif"
    save_gif(frames, path, fps=5)
    back = iio.imread(path, index=None)
    assert back.shape[0] == 4
    assert back.shape[1:3] == frames[0].shape[:2]
    # palette colours survive exactly (only a handful of colours per frame)
    assert np.array_equal(back[0][..., :3], frames[0])


def test_save_gif_rejects_bad_frames(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        save_gif([], tmp_path / "a.gif")
    with pytest.raises(ValueError):
        save_gif([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)], tmp_path / "b.gif")


def test_bad_inputs() -> None:
    with pytest.raises(ValueError):
        render_ascii(np.zeros((2, 3), np.int64), np.zeros(3, np.uint8), FLAT)
    with pytest.raises(ValueError):
        render_rgb(block(1, 1), np.zeros(1, np.uint8), FLAT, cell_px=0)
    with pytest.raises(ValueError):
        render_ascii(block(1, 1), np.zeros(1, np.uint8), FLAT, x_range=(3, 3))
