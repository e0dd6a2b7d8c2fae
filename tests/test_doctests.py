"""The runnable examples in the docstrings people read first."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["ca_env.core.simulator", "ca_env.envs.parallel", "ca_env.envs.aec"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name: str) -> None:
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0
