"""The documentation site and the tutorials: built strictly, pictured, and run, so neither can rot.

The strict build fails on any warning (a broken link, a missing cross-reference, a docstring
mkdocstrings cannot read). Two pages are screenshot with headless Chromium into ``site-shots/``
(ignored by git), together with ``site-shots/build.json`` (the build's wall time). Every script
in ``tutorials/`` runs with a small budget (marker ``tutorial``; those on Ray skip without it).
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHOTS = REPO / "site-shots"
HOOK = REPO / "docs" / "hooks" / "site.py"
ENV = {**os.environ, "OMP_WAIT_POLICY": "passive", "NUMBA_NUM_THREADS": "1", "NO_MKDOCS_2_WARNING": "1"}

#: script -> (arguments of its small run, a line its output must contain, optional extras it needs)
TUTORIALS = {
    "write_a_rule_set": (["--rounds", "60"], "verify 3x2 round-robin: 172 states", ()),
    "maskable_ppo_to_leaderboard": (
        ["--timesteps", "2000"],
        "leaderboard written to",
        ("torch", "sb3_contrib"),
    ),
    "cleanrl_parallel_env": (["--iterations", "2", "--num-steps", "32"], "iteration 2:", ("torch",)),
    "rllib_parallel_env": (["--iterations", "1"], "iteration 1:", ("ray", "torch")),
    "evaluate_on_ray": (["--tasks", "flat-3x2"], "'evaluated': 6", ("ray",)),
    "benchmarl_mappo": (
        ["--iterations", "1", "--worlds", "4", "--frames", "200", "--rounds", "20"],
        "benchmark flat-10x5 (20 rounds, 1 seed(s)): mappo velocity",
        ("torch", "torchrl", "benchmarl"),
    ),
    "submit_a_policy": (["--iterations", "2", "--num-steps", "16"], "(agent@", ("torch",)),
}


def _hook():
    spec = importlib.util.spec_from_file_location("ca_env_docs_site", HOOK)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built once with ``mkdocs build --strict`` into a temporary folder."""
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    out = tmp_path_factory.mktemp("site")
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=900,
    )
    seconds = time.perf_counter() - start
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "WARNING" not in proc.stderr, proc.stderr[-4000:]
    SHOTS.mkdir(exist_ok=True)
    (SHOTS / "build.json").write_text(json.dumps({"strict_build_s": round(seconds, 1)}) + "\n")
    return out


def test_every_registered_id_and_tutorial_has_a_page(site: Path) -> None:
    from ca_env.envs.registration import registry

    for env_id in registry:
        name = env_id.split("/", 1)[1]
        html = (site / "envs" / name / "index.html").read_text(encoding="utf-8")
        assert f'src="../gifs/{name}.gif"' in html, name
        for section in ("Description", "Action Space", "Observation Space", "Rewards", "Episode End"):
            assert f">{section}<" in html, (name, section)
        assert (site / "envs" / "gifs" / f"{name}.gif").stat().st_size > 1000
    for script in (REPO / "tutorials").glob("*.py"):
        assert (site / "tutorials" / script.stem / "index.html").is_file(), script.name
    assert "<!-- ca_env:" not in "".join(p.read_text(encoding="utf-8") for p in site.rglob("*.html"))


def test_generated_parts_come_from_the_code(site: Path) -> None:
    rulelang = (site / "rulelang" / "index.html").read_text(encoding="utf-8")
    assert "my.rules:1:1: no rules in file" in rulelang  # the loader's own message
    verifier = (site / "verifier" / "index.html").read_text(encoding="utf-8")
    assert (
        "172 states" in verifier and "counterexample to safety" in verifier and "safety violated" in verifier
    )
    board = (REPO / "leaderboard" / "LEADERBOARD.md").read_text(encoding="utf-8")
    first_policy = re.search(r"^\| 1 \| ([^|]+) \|", board, re.M)
    benchmark = (site / "benchmark" / "index.html").read_text(encoding="utf-8")
    if first_policy:  # whatever the board holds now is embedded, not a copy
        assert f"<td>{first_policy[1].strip()}</td>" in benchmark
    from ca_env.bench import report
    from ca_env.bench.suite import DEFAULT_SUITE, get_suite

    start = (site / "getting-started" / "index.html").read_text(encoding="utf-8")
    suite = get_suite(DEFAULT_SUITE)
    assert f"suite <strong>{suite.version}</strong>" in start and f"{len(suite.tasks)} tasks" in start
    for name in (report.PLOT_IQM, report.PLOT_SEEDS, report.PLOT_PROFILES):
        assert name in start
    assert "velocity.png" not in start and "connectivity.png" not in start
    for png in ("slide", "convex", "concave", "no-surface", "no-way-past", "obstacle"):
        assert (site / "model" / "moves" / f"{png}.png").is_file()


def test_api_pages_show_no_raw_roles(site: Path) -> None:
    pages = sorted((site / "api").rglob("*.html"))
    assert len(pages) >= 6
    for page in pages:
        html = page.read_text(encoding="utf-8")
        raw = re.findall(r":(?:class|func|meth|mod|data|attr|exc|obj):<code>", html)
        assert not raw, (page.relative_to(site), len(raw))


def _screenshot(page: Path, png: Path) -> None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no chromium (.ci/run installs it with apt-get)")
    png.unlink(missing_ok=True)
    subprocess.run(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--window-size=1280,1600",
            f"--screenshot={png}",
            page.as_uri(),
        ],
        capture_output=True,
        timeout=180,
        check=True,
    )


@pytest.mark.parametrize(
    "page, shot, must_have",
    [
        ("envs/Locomotion-v1/index.html", "env-Locomotion-v1.png", [r'<img[^>]+src="[^"]+\.gif"', r"<table"]),
        ("benchmark/index.html", "benchmark.png", [r"<table", r"<img[^>]+src=\"[^\"]+\.png\"", r"Ranking"]),
    ],
)
def test_page_renders_in_chromium(site: Path, page: str, shot: str, must_have: list[str]) -> None:
    from PIL import Image, ImageStat

    html = (site / page).read_text(encoding="utf-8")
    for pattern in must_have:
        assert re.search(pattern, html), (page, pattern)
    png = SHOTS / shot
    _screenshot(site / page, png)
    with Image.open(png) as img:
        assert img.format == "PNG" and img.size == (1280, 1600)
        grey = img.convert("L")
        assert ImageStat.Stat(grey).stddev[0] > 10, "a blank screenshot"
        assert len(grey.getcolors(maxcolors=1 << 16) or []) > 20


def test_every_loader_error_is_on_the_rule_language_page() -> None:
    sites, hit = _hook().rule_error_sites()
    missing = sorted(sites - hit)
    assert not missing, (
        f"ca_env/rulelang raises RuleFileError at {missing}, which no example of "
        "RULE_ERRORS in docs/hooks/site.py reaches: add one, so the rule-language page shows it"
    )


def test_tests_named_by_the_pages_exist() -> None:
    named = set()
    for md in (REPO / "docs").rglob("*.md"):
        named |= set(re.findall(r"(tests/\w+\.py)::(\w+)", md.read_text(encoding="utf-8")))
    assert len(named) > 10
    for path, name in sorted(named):
        source = (REPO / path).read_text(encoding="utf-8")
        assert re.search(rf"^def {name}\(", source, re.M), (
            f"{path}::{name} is named in docs/ but does not exist"
        )


@pytest.mark.tutorial
@pytest.mark.parametrize("script", sorted(TUTORIALS))
def test_tutorial_runs(script: str, tmp_path: Path) -> None:
    args, expect, needs = TUTORIALS[script]
    for module in needs:  # the ray and rl extras are optional: skip cleanly without them
        pytest.importorskip(module)
    if "--out" in (REPO / "tutorials" / f"{script}.py").read_text(encoding="utf-8"):
        args = [*args, "--out", str(tmp_path)]
    proc = subprocess.run(
        [sys.executable, str(REPO / "tutorials" / f"{script}.py"), *args],
        cwd=tmp_path,
        env={**ENV, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert expect in proc.stdout, proc.stdout[-3000:]
    if script == "submit_a_policy":  # the place it prints is the board's it wrote
        board = json.loads((tmp_path / "board" / "leaderboard.json").read_text(encoding="utf-8"))
        ranking = [r["policy"] for r in board["ranking"]]
        entry = board["ranking"][ranking.index("agent")]
        line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("agent (agent@"))
        assert f"rank {entry['rank']} of {len(ranking)}, score {entry['score']:.1f}" in line, line
        assert len(ranking) > 2 and "iteration 2:" in proc.stdout


def test_every_tutorial_is_run() -> None:
    scripts = {p.stem for p in (REPO / "tutorials").glob("*.py")}
    assert scripts == set(TUTORIALS), "add the new tutorial to TUTORIALS in tests/test_docs.py"
