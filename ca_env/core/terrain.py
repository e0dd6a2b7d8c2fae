"""Terrain: the obstacles a robot walks over, built from one spec string.

The same spec string is used on the command line and from Python, so an experiment can be
described (and reproduced) by text alone: ``kind:key=value,key=value``, all values ints.

Kinds (``x`` is the first column of the feature; the default robot stands on x in [0, W)):

* ``flat``                               -- just the floor (every y < 0 solid).
* ``step:x=20,h=3``                      -- columns >= x solid from y=0 to y=h-1, forever east.
* ``wall:x=20,h=6,w=1``                  -- one block of width w, height h at columns x..x+w-1.
* ``bumps:x=10,h=2,w=1,gap=4,n=3``       -- n blocks of height h, width w, gap free columns apart.
* ``stairs:x=10,h=1,w=3,n=3``            -- n steps, each h higher and w columns deep; the top
  height continues forever east.
* ``pits:x=10,d=1,w=2,gap=6,n=1``        -- n holes in the floor (free from y=-1 down to y=-d),
  each w wide, gap columns apart.
* ``random:h=3,seed=0,x=10,length=60``   -- columns x..x+length-1 get a height drawn uniformly from
  0..h with ``numpy.random.default_rng(seed)``; flat elsewhere.
* ``map:PATH``                           -- an ASCII map file (format below).

Map file format (``map:PATH``)::

    ; lines starting with ';' are comments (allowed anywhere)
    origin: x=-2 y=-2
    ......OO
    ..OO..OO
    OO..OOOO

* Rows are listed top to bottom; ``O`` or ``#`` is an obstacle, ``.`` is free.
* The bottom-left character is world (0, 0) unless the optional header line
  ``origin: x=X y=Y`` (before the first row) gives its world coordinates -- use a negative Y to
  draw pits into the floor (the example above has its bottom row at y = -2).
* Rows may be ragged: short rows are padded with ``.`` on the right. Trailing whitespace is
  ignored; blank lines before the first and after the last row are ignored, blank lines between
  rows are rows of free cells.
* Cells the file does not cover follow the default world: solid below y = 0, free above. West and
  east of the file its edge columns repeat forever, as for every terrain.

The resulting :class:`Terrain` is a finite map; west/east of it the edge column repeats, below it
everything is solid, above it everything is free. ``Terrain.spec`` is the canonical spec (keys in
a fixed order, defaults filled in) so ``parse_terrain(t.spec) == t``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ca_env.core.limits import check_bytes, max_bytes, read_capped

__all__ = ["Terrain", "TerrainError", "parse_terrain", "terrain_spec_help"]


class TerrainError(ValueError):
    """A terrain spec or map file is invalid; the message says which and why, on one line."""


@dataclass(frozen=True, eq=False)
class Terrain:
    """Obstacles given on a finite map. West/east of the map its edge column repeats forever
    (so a step rises forever); below the map everything is solid; above it everything is free."""

    solid: np.ndarray  # (height, width) bool; row 0 is world y == y_min, column 0 is x == x_min
    x_min: int
    y_min: int  # <= -1 always: the map always includes at least one floor row (y = -1)
    spec: str  # the spec string it was made from (canonical form)
    _tops: np.ndarray = field(init=False, repr=False)  # per column: 1 + highest solid y, >= 0

    def __post_init__(self) -> None:
        solid = np.array(self.solid, dtype=bool, copy=True)
        if solid.ndim != 2 or solid.shape[0] < 1 or solid.shape[1] < 1:
            raise ValueError(f"Terrain.solid must be a non-empty 2D array, got {solid.shape}")
        if self.y_min > -1:
            raise ValueError(f"Terrain.y_min must be <= -1 (map must hold y=-1), got {self.y_min}")
        if self.y_min + solid.shape[0] < 0:
            raise ValueError("Terrain.solid must reach at least row y = -1")
        solid.flags.writeable = False  # shared freely; must not change under a simulator
        object.__setattr__(self, "solid", solid)
        object.__setattr__(self, "x_min", int(self.x_min))
        object.__setattr__(self, "y_min", int(self.y_min))
        # Per-column top (1 + highest solid y, >= 0), used by y_top / max_height_between.
        h = solid.shape[0]
        any_solid = solid.any(axis=0)
        highest = h - 1 - np.argmax(solid[::-1, :], axis=0)
        tops = np.where(any_solid, self.y_min + highest + 1, 0)
        tops = np.maximum(tops, 0).astype(np.int64)
        tops.flags.writeable = False
        object.__setattr__(self, "_tops", tops)

    # -- equality: ndarray fields need explicit comparison ---------------------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Terrain):
            return NotImplemented
        return (
            self.x_min == other.x_min
            and self.y_min == other.y_min
            and self.spec == other.spec
            and self.solid.shape == other.solid.shape
            and bool(np.array_equal(self.solid, other.solid))
        )

    def __hash__(self) -> int:
        return hash((self.spec, self.x_min, self.y_min, self.solid.shape, self.solid.tobytes()))

    def __repr__(self) -> str:
        h, w = self.solid.shape
        return f"Terrain({self.spec!r}, x_min={self.x_min}, y_min={self.y_min}, shape=({h}, {w}))"

    # -- queries ---------------------------------------------------------------------------
    @property
    def width(self) -> int:
        """Number of map columns (x_min .. x_min + width - 1)."""
        return int(self.solid.shape[1])

    @property
    def height(self) -> int:
        """Number of map rows (y_min .. y_min + height - 1)."""
        return int(self.solid.shape[0])

    def is_obstacle(self, x: int, y: int) -> bool:
        """Whether world cell (x, y) is solid (scalar convenience for tests and tools)."""
        row = y - self.y_min
        if row < 0:
            return True
        if row >= self.solid.shape[0]:
            return False
        col = min(max(x - self.x_min, 0), self.solid.shape[1] - 1)
        return bool(self.solid[row, col])

    def obstacles(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Vectorized ``is_obstacle``: xs and ys broadcast together; returns a bool array."""
        xs = np.asarray(xs, dtype=np.int64)
        ys = np.asarray(ys, dtype=np.int64)
        h, w = self.solid.shape
        rows = ys - self.y_min
        cols = np.clip(xs - self.x_min, 0, w - 1)
        inside = self.solid[np.clip(rows, 0, h - 1), cols]
        return np.where(rows < 0, True, np.where(rows >= h, False, inside))

    @property
    def y_top(self) -> int:
        """1 + highest y holding an obstacle (0 for flat ground); above it all is free."""
        return int(self._tops.max())

    def column_tops(self, xs: np.ndarray) -> np.ndarray:
        """1 + highest solid y of each column in xs (>= 0), vectorized."""
        cols = np.clip(np.asarray(xs, dtype=np.int64) - self.x_min, 0, self.solid.shape[1] - 1)
        return self._tops[cols]

    def fill_columns(self, out: np.ndarray, x_start: int, y_start: int) -> None:
        """Write obstacle flags (1/0) into ``out``: out[r, c] <-> world (x_start + c, y_start + r).

        Vectorized so the simulator can refill its window cheaply whenever it shifts.
        """
        rows, cols = out.shape
        ys = np.arange(y_start, y_start + rows, dtype=np.int64)[:, None]
        xs = np.arange(x_start, x_start + cols, dtype=np.int64)[None, :]
        out[...] = self.obstacles(xs, ys)

    def max_height_between(self, x0: int, x1: int) -> int:
        """Tallest obstacle top (>= 0) in columns [x0, x1); 0 for an empty range."""
        if x1 <= x0:
            return 0
        w = self.solid.shape[1]
        lo = x0 - self.x_min
        hi = x1 - self.x_min  # exclusive
        tops = self._tops
        best = 0
        if lo < 0:  # the range reaches west of the map: the west column repeats there
            best = int(tops[0])
        if hi > w:  # ... or east of it
            best = max(best, int(tops[w - 1]))
        a, b = max(lo, 0), min(hi, w)
        if a < b:
            best = max(best, int(tops[a:b].max()))
        return best


# -- spec parsing ----------------------------------------------------------------------------

_REQUIRED = object()

# kind -> ordered (key, default, minimum); order is the canonical order.
_KINDS: dict[str, tuple[tuple[str, object, int | None], ...]] = {
    "flat": (),
    "step": (("x", _REQUIRED, None), ("h", _REQUIRED, 1)),
    "wall": (("x", _REQUIRED, None), ("h", _REQUIRED, 1), ("w", 1, 1)),
    "bumps": (
        ("x", _REQUIRED, None),
        ("h", _REQUIRED, 1),
        ("w", 1, 1),
        ("gap", 4, 0),
        ("n", 3, 1),
    ),
    "stairs": (("x", _REQUIRED, None), ("h", 1, 1), ("w", 3, 1), ("n", 3, 1)),
    "pits": (("x", _REQUIRED, None), ("d", 1, 1), ("w", 2, 1), ("gap", 6, 0), ("n", 1, 1)),
    "random": (("h", _REQUIRED, 0), ("seed", 0, 0), ("x", 10, None), ("length", 60, 1)),
}

# Guard against specs that would allocate absurd maps (e.g. a typo of h=3000000).
_MAX_EXTENT = 1_000_000

_INT_RE = re.compile(r"[+-]?\d+")


def terrain_spec_help() -> str:
    """One paragraph describing the spec kinds, for CLI ``--help``."""
    return (
        "Terrain spec 'kind:key=value,...' (ints): "
        "flat; "
        "step:x=X,h=H (rise of H from column X on); "
        "wall:x=X,h=H[,w=1] (block at X..X+w-1); "
        "bumps:x=X,h=H[,w=1,gap=4,n=3] (n blocks, gap columns apart); "
        "stairs:x=X[,h=1,w=3,n=3] (n steps of rise h, depth w; stays at the top); "
        "pits:x=X[,d=1,w=2,gap=6,n=1] (holes of depth d in the floor); "
        "random:h=H[,seed=0,x=10,length=60] (column heights uniform in 0..H); "
        "map:PATH (ASCII file: rows top to bottom, 'O'/'#' obstacle, '.' free, bottom row y=0 "
        "unless an 'origin: x=X y=Y' header gives the bottom-left cell; ';' comments)."
    )


def _parse_keys(spec: str, kind: str, rest: str) -> dict[str, int]:
    """Parse 'k=v,k=v' for ``kind``, fill defaults and check ranges."""
    schema = _KINDS[kind]
    known = {k for k, _, _ in schema}
    given: dict[str, int] = {}
    if rest.strip():
        for item in rest.split(","):
            item = item.strip()
            if not item:
                raise TerrainError(f"terrain spec {spec!r}: empty key=value item")
            key, eq, value = item.partition("=")
            key, value = key.strip(), value.strip()
            if not eq:
                raise TerrainError(f"terrain spec {spec!r}: expected key=value, got {item!r}")
            if key not in known:
                allowed = ", ".join(k for k, _, _ in schema) or "none"
                raise TerrainError(
                    f"terrain spec {spec!r}: unknown key {key!r} for {kind!r} (keys: {allowed})"
                )
            if key in given:
                raise TerrainError(f"terrain spec {spec!r}: key {key!r} given twice")
            if not _INT_RE.fullmatch(value):
                raise TerrainError(f"terrain spec {spec!r}: key {key!r} must be an int, got {value!r}")
            given[key] = int(value)
    out: dict[str, int] = {}
    for key, default, minimum in schema:
        if key in given:
            v = given[key]
        elif default is _REQUIRED:
            raise TerrainError(f"terrain spec {spec!r}: missing required key {key!r} for {kind!r}")
        else:
            v = int(default)  # type: ignore[call-overload]
        if minimum is not None and v < minimum:
            raise TerrainError(f"terrain spec {spec!r}: key {key!r} must be >= {minimum}, got {v}")
        if abs(v) > _MAX_EXTENT:
            raise TerrainError(
                f"terrain spec {spec!r}: key {key!r}={v} is out of range (|value| <= {_MAX_EXTENT})"
            )
        out[key] = v
    return out


def _canonical(kind: str, params: dict[str, int]) -> str:
    if not params:
        return kind
    return kind + ":" + ",".join(f"{k}={params[k]}" for k, _, _ in _KINDS[kind])


def _from_tops(x_min: int, tops: np.ndarray, spec: str, y_min: int = -1) -> Terrain:
    """Heightmap terrain: column i (world x_min + i) is solid for y_min <= y < tops[i].

    A top <= y_min leaves the whole map column free (a pit reaching down to y_min; below the map
    is solid), so floors, features and pits are all one heightmap.
    """
    tops = np.asarray(tops, dtype=np.int64)
    y_hi = max(int(tops.max()), 0)
    ys = np.arange(y_min, y_hi, dtype=np.int64)[:, None]
    solid = ys < tops[None, :]
    return Terrain(solid=solid, x_min=x_min, y_min=y_min, spec=spec)


def _map_bytes(rows: int, cols: int) -> int:
    """Peak bytes of building a ``rows x cols`` map: the bool map, its copies (the Terrain's own,
    the world's uint8 copy, a reversed scan) and the int64 row and column vectors."""
    return 4 * rows * cols + 32 * cols + 8 * rows


def _extent(kind: str, p: dict[str, int]) -> tuple[int, int]:
    """(rows, columns) of the map :func:`_build` makes for ``kind`` with keys ``p``, from the keys
    alone, so a spec asking for gigabytes is refused before any array exists."""
    if kind == "flat":
        return 1, 1
    x = p["x"]
    x_min = min(x, 0) - 1
    if kind == "step":
        return p["h"] + 1, x - x_min + 1
    if kind == "wall":
        return p["h"] + 1, x + p["w"] + 1 - x_min
    if kind == "bumps":
        end = x + (p["n"] - 1) * (p["w"] + p["gap"]) + p["w"]
        return p["h"] + 1, end + 1 - x_min
    if kind == "stairs":
        return p["n"] * p["h"] + 1, x + p["n"] * p["w"] - x_min
    if kind == "pits":
        end = x + (p["n"] - 1) * (p["w"] + p["gap"]) + p["w"]
        return p["d"], end + 1 - x_min
    if kind == "random":
        return p["h"] + 1, x + p["length"] + 1 - x_min
    raise AssertionError(kind)  # pragma: no cover - _KINDS and _extent must agree


def _build(kind: str, p: dict[str, int], spec: str) -> Terrain:
    rows, cols = _extent(kind, p)
    check_bytes(_map_bytes(rows, cols) + (8 * p["length"] if kind == "random" else 0), f"terrain {spec!r}")
    if kind == "flat":
        return _from_tops(-1, np.zeros(1, np.int64), spec)
    x = p["x"]
    x_min = min(x, 0) - 1  # the west edge column (repeated forever) is plain floor
    if kind == "step":
        tops = np.zeros(x - x_min + 1, np.int64)
        tops[-1] = p["h"]  # the last column repeats east: the step rises forever
        return _from_tops(x_min, tops, spec)
    if kind == "wall":
        tops = np.zeros(x + p["w"] + 1 - x_min, np.int64)
        tops[x - x_min : x - x_min + p["w"]] = p["h"]
        return _from_tops(x_min, tops, spec)
    if kind == "bumps":
        pitch = p["w"] + p["gap"]
        end = x + (p["n"] - 1) * pitch + p["w"]  # exclusive
        tops = np.zeros(end + 1 - x_min, np.int64)
        for i in range(p["n"]):
            a = x + i * pitch - x_min
            tops[a : a + p["w"]] = p["h"]
        return _from_tops(x_min, tops, spec)
    if kind == "stairs":
        end = x + p["n"] * p["w"]  # exclusive; the last column is the top step, repeated east
        xs = np.arange(x_min, end, dtype=np.int64)
        tops = np.where(xs >= x, ((xs - x) // p["w"] + 1) * p["h"], 0)
        return _from_tops(x_min, tops, spec)
    if kind == "pits":
        y_min = -p["d"]
        pitch = p["w"] + p["gap"]
        end = x + (p["n"] - 1) * pitch + p["w"]
        tops = np.zeros(end + 1 - x_min, np.int64)
        for i in range(p["n"]):
            a = x + i * pitch - x_min
            tops[a : a + p["w"]] = y_min  # nothing solid in the map column: free down to -d
        return _from_tops(x_min, tops, spec, y_min=y_min)
    if kind == "random":
        rng = np.random.default_rng(p["seed"])
        heights = rng.integers(0, p["h"] + 1, size=p["length"])
        tops = np.zeros(x + p["length"] + 1 - x_min, np.int64)
        tops[x - x_min : x - x_min + p["length"]] = heights
        return _from_tops(x_min, tops, spec)
    raise AssertionError(kind)  # pragma: no cover - _KINDS and _build must agree


_ORIGIN_RE = re.compile(r"origin\s*:\s*x\s*=\s*([+-]?\d+)\s*[, ]\s*y\s*=\s*([+-]?\d+)\s*")


def _load_map(path_str: str, spec: str) -> Terrain:
    """Read an ASCII map file (format in the module docstring)."""
    if not path_str.strip():
        raise TerrainError(f"terrain spec {spec!r}: map needs a path ('map:PATH')")
    path = Path(path_str).expanduser()
    cap = max_bytes() // 8  # the text, its lines and the map made of them take several times it
    what = f"map file {path_str!r}"
    try:
        if path.is_file() and path.stat().st_size > cap:
            check_bytes(8 * path.stat().st_size, what)
        with path.open("rb") as stream:  # not only regular files: a pipe or /dev/zero has no size
            text = read_capped(stream, cap, what).decode("utf-8")
    except FileNotFoundError:
        raise TerrainError(f"map file {path_str!r}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TerrainError(f"map file {path_str!r}: cannot read ({exc})") from None

    origin = (0, 0)
    origin_seen = False
    rows: list[tuple[int, str]] = []  # (1-based line number, row text)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip()
        if line.lstrip().startswith(";"):
            continue
        if line.lstrip().lower().startswith("origin"):
            where = f"map file {path_str!r}, line {lineno}"
            if rows:
                raise TerrainError(f"{where}: 'origin:' header must come before the map rows")
            if origin_seen:
                raise TerrainError(f"{where}: 'origin:' header given twice")
            m = _ORIGIN_RE.fullmatch(line.strip())
            if not m:
                raise TerrainError(f"{where}: bad header {line.strip()!r}, expected 'origin: x=X y=Y'")
            origin = (int(m.group(1)), int(m.group(2)))
            if max(abs(origin[0]), abs(origin[1])) > _MAX_EXTENT:
                raise TerrainError(f"{where}: origin {origin} is out of range (|x|, |y| <= {_MAX_EXTENT})")
            origin_seen = True
            continue
        if not line and not rows:
            continue  # blank lines before the first row
        for col, ch in enumerate(line, start=1):
            if ch not in "O#.":
                raise TerrainError(
                    f"map file {path_str!r}, line {lineno}, column {col}: unknown character "
                    f"{ch!r} (use 'O' or '#' for obstacles, '.' for free)"
                )
        rows.append((lineno, line))
    while rows and not rows[-1][1]:
        rows.pop()  # blank lines after the last row
    if not rows:
        raise TerrainError(f"map file {path_str!r}: empty map (no rows)")

    width = max(len(r) for _, r in rows)
    if width == 0:  # pragma: no cover - rows are stripped of blank edges, so some row has text
        raise TerrainError(f"map file {path_str!r}: empty map (no cells)")
    n = len(rows)
    ox, oy = origin
    y_min = min(oy, -1)
    y_hi = max(oy + n, 0)  # exclusive
    check_bytes(_map_bytes(y_hi - y_min, width) + n * width, f"map file {path_str!r}")
    drawn = np.zeros((n, width), dtype=bool)
    for i, (_, r) in enumerate(rows):
        if r:
            drawn[n - 1 - i, : len(r)] = np.frombuffer(r.encode("ascii"), np.uint8) != ord(".")

    # Cells outside the drawing follow the default world: solid below y=0, free above.
    ys = np.arange(y_min, y_hi)[:, None]
    solid = np.broadcast_to(ys < 0, (y_hi - y_min, width)).copy()
    solid[oy - y_min : oy - y_min + n, :] = drawn
    return Terrain(solid=solid, x_min=ox, y_min=y_min, spec=spec)


def parse_terrain(spec: str) -> Terrain:
    """Build a Terrain from a spec string (see the module docstring); raise TerrainError."""
    if not isinstance(spec, str):
        raise TerrainError(f"terrain spec must be a string, got {type(spec).__name__}")
    text = spec.strip()
    kind, _, rest = text.partition(":")
    kind = kind.strip().lower()
    if kind == "map":
        path = rest.strip()
        return _load_map(path, spec=f"map:{path}" if path else spec)
    if kind not in _KINDS:
        kinds = ", ".join([*_KINDS, "map"])
        raise TerrainError(f"terrain spec {spec!r}: unknown kind {kind!r} (kinds: {kinds})")
    params = _parse_keys(spec, kind, rest)
    return _build(kind, params, _canonical(kind, params))
