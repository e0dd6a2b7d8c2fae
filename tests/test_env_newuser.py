"""What a new user of the envs trips over: the AEC env before reset(), rgb_array frames that
change size within an episode, and ``human`` mode that neither drew on step nor said it fell
back to text."""

from __future__ import annotations

import warnings

import numpy as np
import pettingzoo
import pytest

import ca_env
import ca_env.envs.rendering as rendering
from ca_env.core.render import COLOR_MODULE, COLOR_MODULE_ACTIVE
from ca_env.envs.agents import PolicyAgent
from ca_env.policies import RulePolicy


def test_aec_before_reset_is_a_clear_error() -> None:
    env = ca_env.make_aec("ca_env/Locomotion-v0", shape="3x2")
    with pytest.raises(AttributeError, match="cannot be accessed before reset"):
        env.last()
    with pytest.raises(AssertionError, match="reset"):
        env.step(0)
    with pytest.raises(AssertionError, match="reset"):
        env.observe("module_0")
    env.reset(seed=0)
    obs, *_ = env.last()
    assert obs["observation"].dtype == np.int8
    assert env.lattice is env.unwrapped.lattice  # attributes reach the env through the wrapper


def test_pettingzoo_make_aec_is_order_enforced_too() -> None:
    env = pettingzoo.make("aec", "ca_env/Locomotion-v0", shape="3x2", max_cycles=3)
    with pytest.raises(AssertionError, match="reset"):
        env.step(0)


@pytest.mark.parametrize("env_id", ["ca_env/Obstacles-v0", "ca_env/Locomotion-v0"])
def test_rgb_array_frames_keep_one_size_per_episode(env_id: str) -> None:
    env = ca_env.make(env_id, render_mode="rgb_array", max_cycles=300)
    act = PolicyAgent(RulePolicy("five"), env, seed=0)
    obs, _ = env.reset(seed=0)
    shapes = {env.render().shape}
    xs = [env.unwrapped.lattice.world.pos[0][:, 0].mean()]
    while env.agents:
        obs, *_ = env.step(act(obs))
        frame = env.render()
        shapes.add(frame.shape)
        xs.append(env.unwrapped.lattice.world.pos[0][:, 0].mean())
    assert len(shapes) == 1, shapes
    assert xs[-1] - xs[0] > 10  # the robot walked well out of the first window: the view follows it
    frame = env.render()
    module_pixels = np.all(frame == np.array(COLOR_MODULE), axis=2)
    module_pixels |= np.all(frame == np.array(COLOR_MODULE_ACTIVE), axis=2)
    assert module_pixels.any()  # the robot is in the picture at the end
    env.reset(seed=1)
    assert env.render().shape in shapes


def test_human_mode_draws_on_step_and_says_once_it_prints_text(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setattr(rendering, "_warned_no_display", False)
    import matplotlib

    matplotlib.use("Agg")
    env = ca_env.make("ca_env/Locomotion-v0", shape="3x2", render_mode="human", max_cycles=5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env.reset(seed=0)
        for _ in range(3):
            env.step(dict.fromkeys(env.agents, 0))
    out = capsys.readouterr().out
    assert out.count("#") >= 4 * 6  # reset + 3 steps drew the 6 modules each time, unasked
    messages = [str(w.message) for w in caught if "human" in str(w.message)]
    assert len(messages) == 1 and "no display" in messages[0], messages
    aec = ca_env.make_aec("ca_env/Locomotion-v0", shape="3x2", render_mode="human", max_cycles=2)
    aec.reset(seed=0)
    capsys.readouterr()
    aec.step(0)
    assert "#" in capsys.readouterr().out
