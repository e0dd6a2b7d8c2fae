"""``ca-env simulate``: its outputs, and one-line errors with exit status 2 for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from ca_env.cli import main
from ca_env.core.simulator import Simulator
from ca_env.rulelang import load_rules

JSON_KEYS = {"modules", "rounds", "velocity", "moves", "disconnected_round", "deadlock_round"}


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        code = main(["simulate", *argv])
    except SystemExit as exc:  # argparse rejects before the handler runs
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_json_output_matches_simulator(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(
        capsys, "--rules", "five", "--shape", "3x2", "--rounds", "200", "--seed", "3", "--json"
    )
    assert code == 0 and err == ""
    data = json.loads(out)
    assert JSON_KEYS <= data.keys()
    sim = Simulator(load_rules("five"), shape="3x2", seed=3)
    sim.run(200)
    s = sim.summary()
    assert data["modules"] == 6 and data["rounds"] == 200
    assert data["velocity"] == pytest.approx(s.velocity) and data["moves"] == s.moves
    assert data["disconnected_round"] is None and data["deadlock_round"] is None
    assert data["shape"] == "3x2" and data["rules"] == "five" and data["scheduler"] == "round-robin"


def test_json_reports_split_and_deadlock(capsys: pytest.CaptureFixture[str]) -> None:
    _, out, _ = run_cli(capsys, "--shape", "2x3", "--rounds", "100", "--json")
    assert isinstance(json.loads(out)["disconnected_round"], int)
    _, out, _ = run_cli(
        capsys, "--rules", "eight", "--shape", "4x2", "--terrain", "step:x=6,h=2", "--rounds", "200", "--json"
    )
    data = json.loads(out)
    assert isinstance(data["deadlock_round"], int) and data["disconnected_round"] is None


def test_plain_text_summary(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "--shape", "3x2", "--rounds", "10")
    assert code == 0 and "velocity" in out and "never split" in out and len(out.strip().splitlines()) == 1


def test_ascii_shows_every_module(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "--shape", "4x3", "--rounds", "30", "--ascii")
    assert code == 0
    assert sum(line.count("#") for line in out.splitlines()[1:]) == 12


def test_layers_shape(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(capsys, "--shape", "4x3x2", "--rounds", "50", "--json")
    data = json.loads(out)
    assert code == 0 and data["modules"] == 24 and data["shape"] == "4x3x2"
    assert data["disconnected_round"] is None and data["velocity"] > 0


def test_gif_is_readable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gif = tmp_path / "run.gif"
    code, _, err = run_cli(
        capsys, "--shape", "3x2", "--rounds", "40", "--gif", str(gif), "--gif-frames", "10"
    )
    assert code == 0 and err == ""
    with Image.open(gif) as image:
        assert image.format == "GIF"
        assert image.n_frames >= 2
        assert image.size[0] > 0 and image.size[1] > 0


BAD_INPUT = [
    ("impossible shape 0x3", ["--shape", "0x3"], "width must be at least 1"),
    ("shape without height", ["--shape", "3"], "must read WxH"),
    ("zero layers", ["--shape", "2x2x0"], "depth must be at least 1"),
    ("robot overlaps terrain", ["--shape", "10x5", "--terrain", "step:x=3,h=2"], "overlaps terrain"),
    ("unknown terrain", ["--terrain", "moon"], "unknown kind 'moon'"),
    ("negative rounds", ["--rounds", "-5"], "--rounds must be >= 0"),
    ("non-integer seed", ["--seed", "x"], "--seed must be an integer"),
    ("unknown scheduler", ["--scheduler", "chaos"], "invalid choice: 'chaos'"),
    ("unknown rule set", ["--rules", "nine"], "no such rule file"),
]


@pytest.mark.parametrize(("argv", "fragment"), [c[1:] for c in BAD_INPUT], ids=[c[0] for c in BAD_INPUT])
def test_bad_input_is_one_line_exit_2(
    capsys: pytest.CaptureFixture[str], argv: list[str], fragment: str
) -> None:
    short = [] if "--rounds" in argv else ["--rounds", "1"]
    code, out, err = run_cli(capsys, *argv, *short)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("ca-env: error: ") and fragment in lines[0], err


def test_malformed_rule_file_names_line_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.rules"
    bad.write_text("rule R1: move E\n    n @ Z .\n    ? # # ?\n", encoding="utf-8")
    code, out, err = run_cli(capsys, "--rules", str(bad), "--rounds", "1")
    assert code == 2 and out == ""
    assert err.strip() == f"ca-env: error: {bad}:2:9: unknown symbol 'Z' (known: # . ? @ O X n)"


def cli_command() -> list[str]:
    script = Path(sys.executable).parent / "ca-env"
    return [str(script)] if script.exists() else [sys.executable, "-m", "ca_env.cli"]


def test_installed_script_runs() -> None:
    ok = subprocess.run(
        [*cli_command(), "simulate", "--shape", "3x2", "--rounds", "20", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ok.returncode == 0, ok.stderr
    assert JSON_KEYS <= json.loads(ok.stdout).keys()
    bad = subprocess.run(
        [*cli_command(), "simulate", "--scheduler", "chaos"], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and bad.stdout == ""


def test_simulate_json_reports_the_final_extent(capsys) -> None:
    from ca_env.cli import main as cli_main

    assert cli_main(["simulate", "--rules", "five", "--shape", "4x3", "--rounds", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["final_extent"] == [4, 3]
    assert "disconnected_round" in out and "velocity" in out
