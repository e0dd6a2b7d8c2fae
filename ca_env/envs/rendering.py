"""Rendering shared by the env views, and ``record_gif`` to film an episode."""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from ca_env.core.render import frame_ranges, render_ascii, render_rgb, save_gif

RENDER_MODES = ["human", "rgb_array", "ansi"]
_warned_no_display = False


def check_render_mode(render_mode: str | None) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode {render_mode!r} is not one of {RENDER_MODES} (or None)")
    return render_mode


class WorldPainter:
    """Draws world b of a LatticeBatch in one of the render modes.

    ``rgb_array`` frames keep one size for the whole episode (video recorders reject frames that
    change size): the canvas is fixed at the first frame after ``new_episode`` from the robot's
    size and the terrain around it (the robot's window plus its own width and height of room),
    and each frame shows the part of the world around the robot, following it as it moves.
    """

    def __init__(self, cell_px: int = 8) -> None:
        self.cell_px = cell_px
        self._figure: Any = None
        self._canvas: tuple[int, int] | None = None  # (columns, rows) of cells

    def new_episode(self) -> None:
        """Size the canvas afresh at the next frame (called by the envs' ``reset``)."""
        self._canvas = None

    def window(self, lattice, b: int = 0) -> tuple[tuple[int, int], tuple[int, int]]:
        """(x_range, y_range) of the next frame: the canvas size, placed around the robot."""
        w = lattice.world
        (x0, x1), (y0, y1) = frame_ranges([w.pos[b]], w.terrain)
        if self._canvas is None:
            xs, ys = w.pos[b][:, 0], w.pos[b][:, 1]
            width = int(xs.max() - xs.min()) + 1 if len(xs) else 1
            height = int(ys.max() - ys.min()) + 1 if len(ys) else 1
            self._canvas = (x1 - x0 + width, y1 - y0 + height)
        cols, rows = self._canvas
        left = (x0 + x1 - cols) // 2  # centred on the robot's window (cropped if it got wider)
        bottom = y0 if y1 - y0 <= rows else y1 - rows  # floor row shown unless the robot climbed
        return (left, left + cols), (bottom, bottom + rows)

    def frame(self, lattice, b: int = 0) -> np.ndarray:
        w = lattice.world
        x_range, y_range = self.window(lattice, b)
        return render_rgb(
            w.pos[b], w.state[b], w.terrain, cell_px=self.cell_px, x_range=x_range, y_range=y_range
        )

    def text(self, lattice, b: int = 0) -> str:
        w = lattice.world
        return render_ascii(w.pos[b], w.state[b], w.terrain)

    def render(self, lattice, mode: str | None, b: int = 0) -> np.ndarray | str | None:
        if mode is None:
            return None
        if mode == "rgb_array":
            return self.frame(lattice, b)
        if mode == "ansi":
            return self.text(lattice, b)
        self._show(lattice, b)
        return None

    def _show(self, lattice, b: int) -> None:
        """A matplotlib window when an interactive backend is available, else text on stdout."""
        try:
            import matplotlib

            interactive = matplotlib.get_backend().lower() not in (
                "agg",
                "pdf",
                "svg",
                "ps",
                "cairo",
                "template",
            )
            interactive = interactive and bool(os.environ.get("DISPLAY") or sys.platform != "linux")
        except ImportError:
            interactive = False
        if not interactive:
            global _warned_no_display
            if not _warned_no_display:
                _warned_no_display = True
                warnings.warn(
                    "ca_env: render_mode='human' has no display here (no DISPLAY, or a non-interactive "
                    "matplotlib backend): printing text frames to stdout instead",
                    RuntimeWarning,
                    stacklevel=4,
                )
            print(self.text(lattice, b), end="\n\n")
            return
        import matplotlib.pyplot as plt

        img = self.frame(lattice, b)
        if self._figure is None:
            self._figure = plt.figure("ca_env")
            self._image = plt.imshow(img)
            plt.axis("off")
        else:
            self._image.set_data(img)
        plt.pause(0.001)

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None
        self._canvas = None


def record_gif(
    env,
    policy_or_actions_fn: Any,
    path: str | os.PathLike,
    rounds: int = 100,
    seed: int | None = 0,
    fps: int = 10,
    cell_px: int = 8,
) -> int:
    """Run one episode of a ParallelEnv (``ca_env.make(...)``) for at most ``rounds`` rounds and
    write it as a GIF with one fixed frame window. ``policy_or_actions_fn`` is a
    :class:`ca_env.policies.Policy` or a callable ``observations -> actions`` dict.
    Returns the number of frames written (rounds played + 1)."""
    from ca_env.envs.agents import PolicyAgent
    from ca_env.policies import Policy

    act: Callable[[dict], dict] = (
        PolicyAgent(policy_or_actions_fn, env, seed=seed or 0)
        if isinstance(policy_or_actions_fn, Policy)
        else policy_or_actions_fn
    )
    obs, _ = env.reset(seed=seed)
    lattice = env.unwrapped.lattice
    positions = [lattice.world.pos[0].copy()]
    states = [lattice.world.state[0].copy()]
    for _ in range(rounds):
        if not env.agents:
            break
        obs, *_ = env.step(act(obs))
        positions.append(lattice.world.pos[0].copy())
        states.append(lattice.world.state[0].copy())
    x_range, y_range = frame_ranges(positions, lattice.terrain)
    frames = [
        render_rgb(p, s, lattice.terrain, cell_px=cell_px, x_range=x_range, y_range=y_range)
        for p, s in zip(positions, states, strict=True)
    ]
    save_gif(frames, path, fps=fps)
    return len(frames)
