"""Rendering shared by the env views, and ``record_gif`` to film an episode."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from ca_env.core.render import frame_ranges, render_ascii, render_rgb, save_gif

RENDER_MODES = ["human", "rgb_array", "ansi"]


def check_render_mode(render_mode: str | None) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode {render_mode!r} is not one of {RENDER_MODES} (or None)")
    return render_mode


class WorldPainter:
    """Draws world b of a LatticeBatch in one of the render modes."""

    def __init__(self, cell_px: int = 8) -> None:
        self.cell_px = cell_px
        self._figure: Any = None

    def frame(self, lattice, b: int = 0) -> np.ndarray:
        w = lattice.world
        return render_rgb(w.pos[b], w.state[b], w.terrain, cell_px=self.cell_px)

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
