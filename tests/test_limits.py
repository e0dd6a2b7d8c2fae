"""Issue 12, small inputs that asked for gigabytes or never ended: each is refused from the input
alone with one line (exit 2 from the CLI), before any large array exists; long runs stop on
Ctrl-C with what they have."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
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
    import ca_env.core.terrain as terrain

    monkeypatch.setenv(MAX_BYTES_ENV, "64M")
    asked: list[int] = []
    real = terrain.read_capped

    def spy(stream, cap, what):  # what parse_terrain reads, counted at the stream
        read = stream.read

        class Counting:
            def read(self, n: int) -> bytes:
                part = read(n)
                asked.append(len(part))
                return part

        return real(Counting(), cap, what)

    monkeypatch.setattr(terrain, "read_capped", spy)
    with pytest.raises(MemoryBoundError, match="map file '/dev/zero' is larger than 8.0 MiB"):
        parse_terrain("map:/dev/zero")
    assert sum(asked) == 8 * 1024**2 + 1  # the cap and one byte more: never the endless rest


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


def test_cli_gif_with_many_frames_is_scaled_to_fit_the_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch
) -> None:
    """2001 frames of a walking 3x2 robot fit 64M only at smaller cells: the GIF is drawn that way
    and says so (a GIF that fits at no size is refused before the run: tests/test_hardening2.py)."""
    monkeypatch.delenv(MAX_BYTES_ENV, raising=False)
    gif = tmp_path / "a.gif"
    argv = ["simulate", "--shape", "3x2", "--rounds", "2000", "--gif", str(gif), "--gif-frames", "100000"]
    code, out, err = run_cli(capsys, *argv, "--max-bytes", "64M")
    assert code == 0 and gif.exists(), (code, out, err)
    assert "to fit the memory bound" in out + err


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
def test_long_run_stops_at_the_next_chunk_on_ctrl_c_with_what_it_has() -> None:
    """Ctrl-C is a KeyboardInterrupt that Python raises between two compiled chunks (numba does
    not see signals): the run stops at that chunk's round boundary, every world at one round."""
    sim = Simulator(load_rules("five"), shape="10x5", batch=4)
    seen: list[int] = []

    def progress(done: int) -> None:  # Ctrl-C lands while the third chunk's report runs
        seen.append(done)
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sim.run(10**12, progress=progress)
    assert sim.rounds == seen[-1] > 0 and seen == sorted(seen)
    assert len({s.rounds for s in sim.summaries()}) == 1  # every world at the same round boundary
    sim.world.check_invariants()
    before = sim.rounds
    sim.run(10)  # and it carries on from there
    assert sim.rounds == before + 10


def test_chunks_follow_the_clock_so_ctrl_c_is_seen_within_a_chunk(monkeypatch: pytest.MonkeyPatch) -> None:
    """How soon Ctrl-C is seen is bounded by the chunk's length, which the run keeps near
    CHUNK_SECONDS whatever the machine's speed: chunks double while they are quick and halve
    while they are slow. A fake clock plays a fast and a slow machine."""
    import ca_env.core.simulator as simulator

    class Clock:
        def __init__(self, step: float) -> None:
            self.t, self.step = 0.0, step

        def perf_counter(self) -> float:
            self.t += self.step / 2  # two reads a chunk: one chunk takes `step` seconds
            return self.t

    for step, expect in ((0.0, "grows"), (10 * simulator.CHUNK_SECONDS, "shrinks")):
        monkeypatch.setattr(simulator, "time", Clock(step))
        sim = Simulator(load_rules("five"), shape="4x2")
        seen: list[int] = []
        sim.run(600, progress=seen.append)
        sizes = np.diff([0, *seen])
        if expect == "grows":
            assert list(sizes[:4]) == [16, 32, 64, 128]
        else:
            assert list(sizes[:6]) == [16, 8, 4, 2, 1, 1]
        assert seen[-1] == 600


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


def test_cli_ctrl_c_reports_the_partial_run_and_exits_130(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The CLI's handling, in process: Ctrl-C during the run (raised at a chunk boundary, as the
    signal is) prints the rounds done as JSON, one line on stderr, and exits 130."""
    import ca_env.cli as cli

    real = cli._progress_bar

    @contextlib.contextmanager
    def interrupting(rounds: int):
        with real(rounds) as update:

            def progress(done: int) -> None:
                update(done)
                if done >= 50:
                    raise KeyboardInterrupt

            yield progress

    monkeypatch.setattr(cli, "_progress_bar", interrupting)
    code, out, err = run_cli(capsys, "simulate", "--rounds", "1000000000000", "--json")
    assert code == 130, err
    result = json.loads(out)
    assert result["interrupted"] is True and 50 <= result["rounds"] < 10**12
    assert err.strip().endswith(f"interrupted after {result['rounds']} of 1000000000000 rounds")


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_cli_sigint_reaches_the_handler_in_a_real_process() -> None:
    """The same through a real SIGINT to a real ``ca-env`` process: exit 130 with the partial
    JSON. The signal is sent once the child is well into its run (after twice the time a child
    takes to start here); no bound on how fast it stops is asserted (a loaded machine decides)."""
    Simulator(load_rules("five"), shape="10x5").run(1)  # numba's on-disk cache is warm for the child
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
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)  # a hang guard, not a speed requirement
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


def test_compile_notice_only_when_slow_cold_and_on_a_terminal() -> None:
    """The notice is printed once, while the block still runs, when the cache is cold and the
    stream a terminal; never when the block ends first, the cache is warm, or output is piped."""
    quick, slow, warm, piped = _Tty(True), _Tty(True), _Tty(True), _Tty(False)
    with compile_notice(quick, after=3600, cold=True):
        pass
    with compile_notice(slow, after=0.0, cold=True):
        for _ in range(1000):  # wait (at most a generous while) for the timer thread to print
            if slow.text:
                break
            time.sleep(0.01)
    with compile_notice(warm, after=0.0, cold=False):
        time.sleep(0.05)
    with compile_notice(piped, after=0.0, cold=True):
        time.sleep(0.05)
    assert quick.text == "" and warm.text == "" and piped.text == ""
    assert slow.text.count("\n") == 1 and "compiling" in slow.text and "about a minute" in slow.text


def test_cold_cache_is_detected(monkeypatch: pytest.MonkeyPatch) -> None:
    import ca_env.warmup as warmup

    monkeypatch.setattr(warmup, "_cached_on_disk", lambda d: False)
    from ca_env.core import kernels

    assert warmup.cache_is_cold() is (not kernels.run_rule_rounds.signatures)
    monkeypatch.setattr(warmup, "_cached_on_disk", lambda d: True)
    assert warmup.cache_is_cold() is False
