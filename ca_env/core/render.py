"""Pictures of one world state: ASCII for terminals/tests, RGB arrays for GIFs and gym rendering.

Ranges are half-open ``(lo, hi)`` in world cells: ``x_range=(0, 5)`` draws columns 0..4. Terrain is
2D, so every layer z shows the same obstacles. Rows are drawn top (north) first.
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image

from ca_env.core.terrain import Terrain

__all__ = [
    "COLOR_FLOOR",
    "COLOR_FREE",
    "COLOR_GAP",
    "COLOR_MODULE",
    "COLOR_MODULE_ACTIVE",
    "COLOR_OBSTACLE",
    "frame_ranges",
    "render_ascii",
    "render_rgb",
    "save_gif",
]

COLOR_FREE = (255, 255, 255)
COLOR_OBSTACLE = (150, 150, 150)  # obstacles at y >= 0
COLOR_FLOOR = (90, 90, 90)  # obstacle cells below y = 0 (the ground)
COLOR_MODULE = (40, 90, 200)  # module in state 0
COLOR_MODULE_ACTIVE = (235, 120, 30)  # module in state 1 (activated in the 22-rule set)
COLOR_GAP = (40, 40, 40)  # separator between the panels of several layers
GRID_SHADE = 0.8  # grid lines are the cell colour darkened by this factor

MARGIN = 2

# Cell codes used internally: index into _PALETTE / _CHARS.
_FREE, _OBST, _FLOOR, _MOD0, _MOD1 = range(5)
_PALETTE = np.array(
    [COLOR_FREE, COLOR_OBSTACLE, COLOR_FLOOR, COLOR_MODULE, COLOR_MODULE_ACTIVE], dtype=np.uint8
)
_CHARS = np.array([".", "O", "O", "#", "A"])

Range = tuple[int, int]


def _as_positions(positions: np.ndarray) -> np.ndarray:
    """(N, 3) int64; (N, 2) input is taken as a single layer z = 0."""
    pos = np.asarray(positions, dtype=np.int64)
    if pos.size == 0:
        return np.zeros((0, 3), np.int64)
    if pos.ndim == 2 and pos.shape[1] == 2:
        pos = np.concatenate([pos, np.zeros((len(pos), 1), np.int64)], axis=1)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {np.shape(positions)}")
    return pos


def _ranges_for(xlo: int, xhi: int, ylo: int, yhi: int, terrain: Terrain) -> tuple[Range, Range]:
    """Window around inclusive module bounds: margin, the floor row y=-1, the terrain in range."""
    x_range = (xlo - MARGIN, xhi + MARGIN + 1)
    top = terrain.max_height_between(*x_range)
    y_range = (min(ylo - MARGIN, -1), max(yhi + MARGIN + 1, top + 1))
    return x_range, y_range


def _default_ranges(
    pos: np.ndarray, terrain: Terrain, x_range: Range | None, y_range: Range | None
) -> tuple[Range, Range]:
    if len(pos):
        xr, yr = _ranges_for(
            int(pos[:, 0].min()),
            int(pos[:, 0].max()),
            int(pos[:, 1].min()),
            int(pos[:, 1].max()),
            terrain,
        )
    else:
        xr, yr = _ranges_for(0, 0, 0, 0, terrain)
    if x_range is not None:
        xr = (int(x_range[0]), int(x_range[1]))
        if y_range is None:  # re-fit the height to the terrain actually shown
            yr = (yr[0], max(yr[1], terrain.max_height_between(*xr) + 1))
    if y_range is not None:
        yr = (int(y_range[0]), int(y_range[1]))
    if xr[1] <= xr[0] or yr[1] <= yr[0]:
        raise ValueError(f"empty render window x_range={xr}, y_range={yr}")
    return xr, yr


def _layers(pos: np.ndarray) -> np.ndarray:
    if not len(pos):
        return np.zeros(1, np.int64)
    return np.arange(int(pos[:, 2].min()), int(pos[:, 2].max()) + 1)


def _cell_codes(
    positions: np.ndarray,
    states: np.ndarray,
    terrain: Terrain,
    x_range: Range | None,
    y_range: Range | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per layer, a (rows, cols) code grid with the top row first; also the layer z values."""
    pos = _as_positions(positions)
    st = np.asarray(states).reshape(-1)
    if len(st) != len(pos):
        raise ValueError(f"states has {len(st)} entries for {len(pos)} modules")
    (x0, x1), (y0, y1) = _default_ranges(pos, terrain, x_range, y_range)
    zs = _layers(pos)
    ys = np.arange(y1 - 1, y0 - 1, -1)[:, None]  # top row first
    xs = np.arange(x0, x1)[None, :]
    obst = terrain.obstacles(xs, ys)
    base = np.where(obst, np.where(ys < 0, _FLOOR, _OBST), _FREE).astype(np.uint8)
    codes = np.repeat(base[None], len(zs), axis=0)
    if len(pos):
        r = (y1 - 1) - pos[:, 1]
        c = pos[:, 0] - x0
        k = pos[:, 2] - zs[0]
        keep = (r >= 0) & (r < codes.shape[1]) & (c >= 0) & (c < codes.shape[2])
        codes[k[keep], r[keep], c[keep]] = np.where(st[keep] == 1, _MOD1, _MOD0)
    return codes, zs


def render_ascii(
    positions: np.ndarray,
    states: np.ndarray,
    terrain: Terrain,
    x_range: Range | None = None,
    y_range: Range | None = None,
) -> str:
    """Text picture, one block per layer ('z=K' headers only when there are several layers).

    '#' module in state 0, 'A' module in state 1, 'O' obstacle (floor included), '.' free.
    """
    codes, zs = _cell_codes(positions, states, terrain, x_range, y_range)
    chars = _CHARS[codes]
    blocks = []
    for z, layer in zip(zs, chars, strict=True):
        text = "\n".join("".join(row) for row in layer)
        blocks.append(f"z={int(z)}\n{text}" if len(zs) > 1 else text)
    return "\n\n".join(blocks)


def render_rgb(
    positions: np.ndarray,
    states: np.ndarray,
    terrain: Terrain,
    cell_px: int = 8,
    x_range: Range | None = None,
    y_range: Range | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 image; several layers become panels stacked vertically (z ascending).

    Each cell is cell_px square; from cell_px >= 4 its first pixel row and column are a grid line
    (the cell colour darkened). Panels are separated by cell_px rows of COLOR_GAP.
    """
    if cell_px < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    codes, _ = _cell_codes(positions, states, terrain, x_range, y_range)
    cells = _PALETTE[codes]  # (L, rows, cols, 3)
    img = np.repeat(np.repeat(cells, cell_px, axis=1), cell_px, axis=2)
    if cell_px >= 4:
        shaded = (cells.astype(np.float32) * GRID_SHADE).astype(np.uint8)
        img[:, ::cell_px, :, :] = np.repeat(shaded, cell_px, axis=2)
        img[:, :, ::cell_px, :] = np.repeat(shaded, cell_px, axis=1)
    n_layers, h, w, _ = img.shape
    if n_layers == 1:
        return np.ascontiguousarray(img[0])
    gap = cell_px
    out = np.empty((n_layers * h + (n_layers - 1) * gap, w, 3), dtype=np.uint8)
    out[...] = COLOR_GAP
    for i in range(n_layers):
        out[i * (h + gap) : i * (h + gap) + h] = img[i]
    return out


def frame_ranges(trajectory_positions: list[np.ndarray], terrain: Terrain) -> tuple[Range, Range]:
    """One (x_range, y_range) window covering every frame, so GIF frames line up."""
    mins, maxs = [], []
    for p in trajectory_positions:
        pos = _as_positions(p)
        if len(pos):
            mins.append(pos[:, :2].min(axis=0))
            maxs.append(pos[:, :2].max(axis=0))
    if not mins:
        return _ranges_for(0, 0, 0, 0, terrain)
    lo = np.min(mins, axis=0)
    hi = np.max(maxs, axis=0)
    return _ranges_for(int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1]), terrain)


def save_gif(frames: list[np.ndarray], path: str | os.PathLike, fps: int = 10) -> None:
    """Write RGB frames (all the same shape) as a GIF that loops forever.

    GIF encoders merge identical consecutive frames (summing their durations), so a reader may
    see fewer frames than were written when the robot stands still; the timing is preserved.
    """
    if not frames:
        raise ValueError("save_gif needs at least one frame")
    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    shape = np.shape(frames[0])
    images = []
    for i, f in enumerate(frames):
        a = np.asarray(f)
        if a.shape != shape or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"frame {i} has shape {a.shape}; expected {shape} (H, W, 3)")
        images.append(Image.fromarray(a.astype(np.uint8, copy=False)))
    images[0].save(
        os.fspath(path),
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(1, round(1000 / fps)),
        loop=0,
    )
