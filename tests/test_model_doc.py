"""The docs point at files that are in the checkout: docs/model.md (the model's specification,
which the README used to send readers outside the repository for) and the paths and tests it
names."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _paths(text: str) -> set[str]:
    return set(re.findall(r"`((?:docs|tests|rules|ca_env|train|benchmarks)/[\w./-]+?)(?:::(\w+))?`", text))


def test_readme_sends_readers_to_the_model_spec_in_the_checkout() -> None:
    readme = (REPO / "README.md").read_text()
    section = readme.split("## The model", 1)[1].split("\n## ", 1)[0]
    assert "`docs/model.md`" in section
    for path, _ in _paths(section):
        assert (REPO / path).exists(), path


def test_model_doc_names_only_files_and_tests_that_exist() -> None:
    text = (REPO / "docs" / "model.md").read_text()
    for part in ("## The lattice", "## Legal moves", "## Schedulers", "## Rule sets", "claims"):
        assert part in text
    named = _paths(text)
    assert any(p.startswith("tests/") for p, _ in named)
    for path, _ in named:
        assert (REPO / path).exists(), path
    # "`tests/x.py::a`, `::b`": every ::name refers to the last file named before it
    current = None
    for m in re.finditer(r"`(tests/\w+\.py)?::(\w+)`", text):
        current = m.group(1) or current
        assert current is not None
        assert f"def {m.group(2)}(" in (REPO / current).read_text(), f"{current}::{m.group(2)}"
