"""JSON out of the package is standard JSON: no ``NaN``/``Infinity`` tokens.

Python's ``json.dumps`` writes ``NaN`` and ``Infinity`` for non-finite floats, which most other
readers (browsers, ``jq``, JavaScript's ``JSON.parse``) reject. :func:`dumps` writes such a
value as ``null`` (it is "no number"), everything else as ``json.dumps`` would, and refuses
anything that would still not be standard (``allow_nan=False``).
"""

from __future__ import annotations

import json
import math
from typing import Any


def finite(value: Any) -> Any:
    """``value`` with every non-finite float (NumPy's too) replaced by None, containers copied."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    if hasattr(value, "dtype") and hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        return finite(value.item())  # a NumPy scalar
    return value


def dumps(value: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite` ``(value)``, strict (``allow_nan=False``)."""
    return json.dumps(finite(value), allow_nan=False, **kwargs)
