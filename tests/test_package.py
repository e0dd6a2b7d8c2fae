"""The project's metadata agrees with the code: one version everywhere, a LICENSE matching
pyproject, every registered env id's history in CHANGELOG.md, a CITATION.cff that cites the paper."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import ca_env
from ca_env.envs.registration import registry

REPO = Path(__file__).resolve().parents[1]
tomllib = pytest.importorskip("tomllib")  # Python 3.11+


def test_version_lives_in_one_place() -> None:
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    assert "version" not in pyproject["project"] and "version" in pyproject["project"]["dynamic"]
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "ca_env.__version__"}
    cff = (REPO / "CITATION.cff").read_text(encoding="utf-8")
    assert re.search(rf'^version: "{re.escape(ca_env.__version__)}"$', cff, re.M)


def test_license_matches_pyproject() -> None:
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    assert pyproject["project"]["license"] == "MIT"
    assert (REPO / "LICENSE").read_text(encoding="utf-8").startswith("MIT License")


def test_every_env_id_has_its_history_in_the_changelog() -> None:
    changelog = (REPO / "CHANGELOG.md").read_text(encoding="utf-8")
    history = changelog[changelog.index("## Environment ids") :]
    for env_id in registry:
        assert f"`{env_id}`" in history, env_id
        version = env_id.rsplit("-", 1)[1]
        assert f"- {version}:" in history, env_id


def test_citation_cites_the_paper() -> None:
    cff = (REPO / "CITATION.cff").read_text(encoding="utf-8")
    for name in ("Butler", "Kotay", "Rus", "Tomita"):
        assert f"family-names: {name}" in cff
    assert "Cellular Automata for Decentralized Control of Self-Reconfigurable Robots" in cff
