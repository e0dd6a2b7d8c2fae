"""Issue 12, small inputs that asked for gigabytes or never ended: each is refused from the input
alone with one line (exit 2 from the CLI), before any large array exists; long runs stop on
Ctrl-C with what they have."""

from __future__ import annotations

import _thread
import json
import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import pytest

from ca_env.cli import compile_notice, main
from ca_env.core.limits import MAX_BYTES_ENV, MemoryBoundError, check_bytes, parse_bytes
from ca_env.core.simulator import MAX_ROUNDS, Simulator
from ca_env.core.terrain import TerrainError, parse_terrain
from ca_env.core.world import WorldBatch
from ca_env.rulelang import load_rules

#: the most any refused input may allocate before its error (the issue's cases took 3 to 5.5 GB)
REFUSED_PEAK = 64 * 1024**2


def _map(tmp_path: Path, text: str) -> str:
    path = tmp_path / "m.txt"
    path.write_text(text, encoding="ascii")
    return f"map:{path}"


HUGE_SPECS = [
    "wall:x=1000,h=1000000",
    "stairs:x=10,h=1000,w=1,n=1000",
    "step:x=1000000,h=1000000",
    "bumps:x=10,h=1000000,w=1000000,gap=1000000,n=1000000",
    "bumps:x=10,h=1000,w=1000,gap=1000,n=1000",
    "random:h=1000000,length=1000000",
    "pits:x=0,d=1000000,w=1000000,gap=1000000,n=1000000",
]


@pytest.mark.parametrize("spec", HUGE_SPECS)
def test_huge_terrain_specs_are_refused_before_allocating(spec: str) -> None:
    tracemalloc.start()
    try:
        with pytest.raises(MemoryBoundError, match=r"terrain '.*' would take about .* over the memory bound"):
            parse_terrain(spec)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < REFUSED_PEAK


def test_map_origin_far_south_is_refused_before_allocating(tmp_path: Path) -> None:
    spec = _map(tmp_path, "origin: x=0 y=-100000000\n.")  # 25 bytes took 4.2 GB
    with pytest.raises(TerrainError, match=r"line 1: origin \(0, -100000000\) is out of range"):
        parse_terrain(spec)
    spec = _map(tmp_path, "origin: x=0 y=-1000000\n" + "." * 2000)  # 2 KB asking for 8 GB
    tracemalloc.start()
    try:
        with pytest.raises(MemoryBoundError, match="map file .* would take about"):
            parse_terrain(spec)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < REFUSED_PEAK


def test_map_origin_out_of_integer_range_is_a_terrain_error(tmp_path: Path) -> None:
    spec = _map(tmp_path, "origin: x=99999999999999999999999 y=0\n.")
    with pytest.raises(TerrainError, match=r"line 1: origin .* is out of range"):
        parse_terrain(spec)


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_map_from_an_endless_file_reads_at_most_the_cap(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(MAX_BYTES_ENV, "64M")
    began = time.perf_counter()
    with pytest.raises(MemoryBoundError, match="map file '/dev/zero' is larger than 8.0 MiB"):
        parse_terrain("map:/dev/zero")
    assert time.perf_counter() - began < 5


def test_big_map_file_is_refused_from_its_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(MAX_BYTES_ENV, "1M")
    path = tmp_path / "big.txt"
    path.write_bytes(b"." * 200_000 + b"\n")
    with pytest.raises(MemoryBoundError, match="big.txt' would take about"):
        parse_terrain(f"map:{path}")


def test_the_bound_is_overridable_and_parsed(monkeypatch: pytest.MonkeyPatch) -> None:
    assert parse_bytes("4G") == 4 * 1024**3 and parse_bytes("512MiB") == 512 * 1024**2
    assert parse_bytes("1000") == 1000
    for bad in ("-1", "lots", "0", "4X"):
        with pytest.raises(ValueError):
            parse_bytes(bad)
    monkeypatch.setenv(MAX_BYTES_ENV, "1K")
    with pytest.raises(
        MemoryBoundError, match=r"x would take about 2.0 KiB, over the memory bound of 1.0 KiB"
    ):
        check_bytes(2048, "x")
    with pytest.raises(MemoryBoundError, match="step:x=20,h=3"):
        parse_terrain("step:x=20,h=3")
    monkeypatch.setenv(MAX_BYTES_ENV, "nonsense")
    with pytest.raises(MemoryBoundError, match=MAX_BYTES_ENV):
        check_bytes(1, "x")
    monkeypatch.delenv(MAX_BYTES_ENV)
    assert parse_terrain("step:x=20,h=3").spec == "step:x=20,h=3"


def test_many_worlds_are_refused_before_allocating() -> None:
    with pytest.raises(MemoryBoundError, match=r"100000000 world\(s\) of a 10x5 robot"):
        WorldBatch.create("10x5", batch=100_000_000)
    with pytest.raises(MemoryBoundError, match="move log"):
        Simulator(load_rules("five"), shape="3x2", log_capacity=10**12)


# ----------------------------------------------------------------------------- the CLI
def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return int(code or 0), out, err


def _one_line_exit_2(code: int, out: str, err: str, fragment: str) -> None:
    assert code == 2 and out == "", (code, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ca-env: error: ") and fragment in lines[0], err


@pytest.mark.parametrize("spec", HUGE_SPECS[:3])
def test_cli_huge_terrain_is_one_line_exit_2(capsys: pytest.CaptureFixture[str], spec: str) -> None:
    _one_line_exit_2(
        *run_cli(capsys, "simulate", "--terrain", spec, "--rounds", "1"), "over the memory bound"
    )


def test_cli_map_origin_cases_are_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    south = _map(tmp_path, "origin: x=0 y=-100000000\n.")
    _one_line_exit_2(*run_cli(capsys, "simulate", "--terrain", south, "--rounds", "1"), "out of range")
    wide = _map(tmp_path, "origin: x=0 y=-1000000\n" + "." * 2000)
    _one_line_exit_2(
        *run_cli(capsys, "simulate", "--terrain", wide, "--rounds", "1"), "over the memory bound"
    )
    (tmp_path / "far.txt").write_text("origin: x=99999999999999999999999 y=0\n.\n", encoding="ascii")
    far = f"map:{tmp_path / 'far.txt'}"
    _one_line_exit_2(*run_cli(capsys, "simulate", "--terrain", far, "--rounds", "1"), "out of range")


def test_cli_max_bytes_flag_sets_the_bound(capsys: pytest.CaptureFixture[str], monkeypatch) -> None:
    monkeypatch.delenv(MAX_BYTES_ENV, raising=False)
    _one_line_exit_2(
        *run_cli(capsys, "simulate", "--max-bytes", "1K", "--rounds", "1"), "over the memory bound of 1.0 KiB"
    )
    _one_line_exit_2(*run_cli(capsys, "simulate", "--max-bytes", "lots", "--rounds", "1"), "--max-bytes")


def test_cli_gif_with_too_many_frames_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch
) -> None:
    monkeypatch.delenv(MAX_BYTES_ENV, raising=False)
    gif = tmp_path / "a.gif"
    argv = ["simulate", "--shape", "3x2", "--rounds", "2000", "--gif", str(gif), "--gif-frames", "100000"]
    _one_line_exit_2(*run_cli(capsys, *argv, "--max-bytes", "64M"), "a GIF of 2001 frames")
    assert not gif.exists()


@pytest.mark.parametrize("rounds", ["18446744073709551616", str(MAX_ROUNDS + 1)])
def test_cli_rounds_past_the_integer_type_are_refused(
    capsys: pytest.CaptureFixture[str], rounds: str
) -> None:
    _one_line_exit_2(
        *run_cli(capsys, "simulate", "--rounds", rounds), f"--rounds must be at most {MAX_ROUNDS}"
    )


def test_simulator_rounds_past_the_counter_are_refused() -> None:
    sim = Simulator(load_rules("five"), shape="3x2")
    with pytest.raises(ValueError, match="round counters are int64"):
        sim.run(2**64)


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    code, out, _ = run_cli(capsys, "--version")
    assert code == 0 and out.strip() == f"ca-env {version('ca-env')}"


# ----------------------------------------------------------------------------- long runs
def test_long_run_stops_within_a_second_of_ctrl_c_with_what_it_has() -> None:
    sim = Simulator(load_rules("five"), shape="10x5", batch=4)
    sim.run(2)  # compiled (or loaded from numba's cache) before the clock starts
    seen: list[int] = []
    timer = threading.Timer(0.5, _thread.interrupt_main)
    began = time.perf_counter()
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        sim.run(10**12, progress=seen.append)
    stopped = time.perf_counter() - began
    timer.cancel()
    assert stopped < 1.5, stopped
    assert sim.rounds > 2 and seen and seen == sorted(seen)
    assert len({s.rounds for s in sim.summaries()}) == 1  # every world at the same round boundary
    sim.world.check_invariants()
    before = sim.rounds
    sim.run(10)  # and it carries on from there
    assert sim.rounds == before + 10


def test_progress_reaches_the_total_and_chunks_change_nothing() -> None:
    seen: list[int] = []
    a = Simulator(load_rules("eight"), shape="6x3", terrain="step:x=9,h=2", batch=3, seed=4)
    a.run(3000, progress=seen.append)
    assert seen[-1] == 3000 and seen == sorted(seen) and len(seen) > 1
    b = Simulator(load_rules("eight"), shape="6x3", terrain="step:x=9,h=2", batch=3, seed=4)
    for part in (1, 999, 2000):
        b.run(part)
    assert a.summaries() == b.summaries()


def _cli() -> list[str]:
    script = Path(sys.executable).parent / "ca-env"
    return [str(script)] if script.exists() else [sys.executable, "-m", "ca_env.cli"]


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_cli_ctrl_c_reports_the_partial_run_and_exits_130() -> None:
    Simulator(load_rules("five"), shape="10x5").run(1)  # numba's on-disk cache is warm for the child
    # how long a child takes to start here (imports, cache loads): the signal must come after that,
    # and a loaded machine (other test workers) can take several seconds
    began = time.perf_counter()
    subprocess.run([*_cli(), "simulate", "--rounds", "1", "--json"], capture_output=True, check=True)
    startup = time.perf_counter() - began
    proc = subprocess.Popen(
        [*_cli(), "simulate", "--rounds", "1000000000000", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(max(6.0, 2 * startup + 2))
    sent = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert time.perf_counter() - sent < 2.0
    assert proc.returncode == 130, err
    result = json.loads(out)
    assert result["interrupted"] is True and 0 < result["rounds"] < 10**12
    assert err.strip().endswith(f"interrupted after {result['rounds']} of 1000000000000 rounds")


class _Tty:
    def __init__(self, tty: bool) -> None:
        self.tty, self.text = tty, ""

    def isatty(self) -> bool:
        return self.tty

    def write(self, s: str) -> int:
        self.text += s
        return len(s)

    def flush(self) -> None:
        pass


def test_compile_notice_only_when_slow_and_on_a_terminal() -> None:
    quick, slow, piped = _Tty(True), _Tty(True), _Tty(False)
    with compile_notice(quick, after=0.5):
        pass
    with compile_notice(slow, after=0.05):
        time.sleep(0.3)
    with compile_notice(piped, after=0.05):
        time.sleep(0.3)
    time.sleep(0.6)
    assert quick.text == "" and piped.text == ""
    assert slow.text.count("\n") == 1 and "compiling" in slow.text
