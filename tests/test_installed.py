"""What a user gets from ``pip install ca-env``: the smoke subset that ``.ci/run`` runs against the
installed wheel (marker ``installed``), from a folder outside the checkout, with the core
dependencies only and again with the ``rl,bench`` extras. It runs in ``make test`` too.

Nothing here reads the checkout: the package's own data (rule sets, course maps, the committed
board) must come from the installed package. With ``CA_ENV_INSTALLED_TEST=1`` (set by .ci/run)
the tests also check that the package was *not* imported from a source tree.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import ca_env

pytestmark = pytest.mark.installed
INSTALLED = os.environ.get("CA_ENV_INSTALLED_TEST") == "1"
ENV = {**os.environ, "OMP_WAIT_POLICY": "passive", "NUMBA_NUM_THREADS": "1"}


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    script = Path(sys.executable).parent / "ca-env"
    exe = [str(script)] if script.exists() else [sys.executable, "-m", "ca_env.cli"]
    return subprocess.run([*exe, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=600)


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def test_the_package_comes_from_where_it_should() -> None:
    from ca_env.bench.identity import checkout_root

    if INSTALLED:
        assert checkout_root() is None, ca_env.__file__
        assert "site-packages" in Path(ca_env.__file__).parts, ca_env.__file__
    else:
        assert checkout_root() is not None


#: modules whose import needs an optional extra, and the module that extra brings
NEEDS = {
    "ca_env.envs.vec": "stable_baselines3",
    "ca_env.envs.rllib": "ray",
    "ca_env.envs.torchrl": "torchrl",
    "ca_env.envs.benchmarl": "benchmarl",
    "ca_env.runtime.ray_actors": "ray",
}


def test_every_module_of_the_package_imports() -> None:
    """A module left out of the wheel (ca_env.search once was) fails here."""
    names = [m.name for m in pkgutil.walk_packages(ca_env.__path__, "ca_env.")]
    assert {"ca_env.search", "ca_env.bench.submit", "ca_env.verify", "ca_env.warmup"} <= set(names)
    for name in [*names, "ca_env.rulesets"]:  # (an editable install maps rulesets from rules/)
        if name in NEEDS and not _has(NEEDS[name]):
            continue
        importlib.import_module(name)


def test_package_data_is_installed() -> None:
    from ca_env.bench.submit import committed_board
    from ca_env.bench.suite import get_suite
    from ca_env.rulelang import BUILTIN_RULE_SETS, load_rules

    for name in BUILTIN_RULE_SETS:
        assert load_rules(name).rules
    for suite in ("v0", "v1"):
        for task in get_suite(suite).tasks:  # course maps resolve from package data
            assert task.name
    board = committed_board()
    assert board is not None and board.is_file() and board.stat().st_size > 10_000


def test_version_is_one_value() -> None:
    from importlib.metadata import version

    assert ca_env.__version__ == version("ca-env")


def test_an_env_passes_pettingzoo_parallel_api_test() -> None:
    from pettingzoo.test import parallel_api_test

    env = ca_env.make("ca_env/Locomotion-v1", shape="3x2", max_cycles=4)
    parallel_api_test(env, num_cycles=8)


def test_cli_simulate_and_a_one_task_bench_run(tmp_path: Path) -> None:
    proc = _cli("simulate", "--rules", "five", "--shape", "4x2", "--rounds", "50", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["rounds"] == 50
    db = tmp_path / "r.sqlite"
    proc = _cli(
        "bench", "run", "--policy", "five", "--tasks", "flat-3x2", "--db", str(db), "--no-report",
        "--workers", "1", "--no-progress", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "five" in proc.stdout and db.is_file()


def test_help_of_every_command_needs_no_extra(tmp_path: Path) -> None:
    from ca_env.cli import SUBCOMMANDS

    for name in SUBCOMMANDS:
        proc = _cli(name, "--help", cwd=tmp_path)
        assert proc.returncode == 0 and name in proc.stdout, (name, proc.stderr)


@pytest.mark.skipif(_has("matplotlib"), reason="the bench extra is installed")
def test_a_missing_extra_is_one_line(tmp_path: Path) -> None:
    proc = _cli("bench", "report", "--out", str(tmp_path / "board"), "--no-gifs", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "ca-env: error: `ca-env bench` needs matplotlib, from the optional extra 'bench': "
        "pip install 'ca-env[bench]'"
    ]


def test_every_policy_of_a_plot_has_its_own_colour_and_marker() -> None:
    from ca_env.bench.report import policy_styles

    names = [f"policy-{i}" for i in range(160)]
    styles = policy_styles(names)
    assert len(set(styles.values())) == 160  # no two alike
    assert len({c for c, _ in list(styles.values())[:20]}) == 20  # the first 20: 20 colours
    assert len({m for _, m in list(styles.values())[:8]}) == 8  # and markers that differ too
