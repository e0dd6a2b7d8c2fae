"""A policy named by a Python callable, ``module:function`` (``ca-env bench submit mypkg.agent:policy``).

The object named is one of:

* a :class:`~ca_env.policies.Policy` instance, or a class or factory called with no arguments
  that returns one;
* a function ``f(neighbourhoods, legal) -> moves`` over a batch (the :class:`Policy` arrays:
  ``(M, 2r+1, 2r+1)`` uint8 categories and ``(M,)`` 9-bit legal masks, to ``(M,)`` direction
  indices). It may carry attributes ``radius`` (default 1), ``name``, ``deterministic`` and
  ``pure`` (default False: a pure function lets the runner remember its decisions).

This runs the named code, as ``python -c "import module"`` would: name only code you trust. The
current directory is importable (as it is for ``python -m``), so a module beside you is found.
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from ca_env.policies.base import Decision, Policy

_SPEC = re.compile(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*")


def is_callable_spec(spec: str) -> bool:
    """Whether ``spec`` reads as ``module:attribute`` (dotted names, nothing else)."""
    return _SPEC.fullmatch(spec) is not None


class FunctionPolicy(Policy):
    """A function from a batch of neighbourhoods and legal masks to moves."""

    def __init__(self, fn: Callable[[np.ndarray, np.ndarray], Any], spec: str) -> None:
        self.fn = fn
        self.name = str(getattr(fn, "name", spec.rsplit(":", 1)[1]))
        self.radius = int(getattr(fn, "radius", 1))
        self.deterministic = bool(getattr(fn, "deterministic", True))
        self.pure = bool(getattr(fn, "pure", False))
        self.spec = spec

    def act(self, neighbourhoods: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> Decision:
        moves = np.asarray(self.fn(neighbourhoods, legal), dtype=np.int64).reshape(-1)
        if moves.shape != (len(legal),):
            raise ValueError(f"policy {self.spec}: returned {moves.shape[0]} moves for {len(legal)} modules")
        return Decision(moves, np.full(len(legal), -1, dtype=np.int64))


def load_callable(spec: str) -> Policy:
    """The policy ``module:attribute`` names (see the module doc)."""
    if not is_callable_spec(spec):
        raise ValueError(f"policy {spec!r}: expected module:function")
    module_name, _, attr = spec.partition(":")
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name and module_name.startswith(err.name):
            raise ValueError(f"policy {spec!r}: no module {err.name!r} (from here: {os.getcwd()})") from None
        raise
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"policy {spec!r}: {module_name} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if isinstance(obj, Policy):
        return obj
    if not callable(obj):
        raise ValueError(f"policy {spec!r}: {attr} is not callable")
    if isinstance(obj, type) or not _required_parameters(obj):
        made = obj()
        if not isinstance(made, Policy):
            raise ValueError(f"policy {spec!r}: {attr}() returned {type(made).__name__}, not a ca_env Policy")
        return made
    return FunctionPolicy(obj, spec)


def _required_parameters(fn: Callable[..., Any]) -> int:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return 2
    return sum(
        p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params
    )
