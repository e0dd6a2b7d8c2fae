"""One bound on the memory an input may make the package allocate, checked before allocating.

A few characters of input (a terrain spec, a map header, a shape, a GIF frame count) can ask for
gigabytes; every builder computes the bytes it is about to take from the input alone and calls
:func:`check_bytes` first, so a typo fails at once with one line instead of swapping or dying in
``MemoryError``. The bound is ``CA_ENV_MAX_BYTES`` (bytes, or with a suffix K/M/G/T, powers of
1024), else :data:`DEFAULT_MAX_BYTES`; ``ca-env simulate --max-bytes`` sets it for one run.
"""

from __future__ import annotations

import os
import re
from typing import IO

#: the bound when ``CA_ENV_MAX_BYTES`` is unset: 2 GiB
DEFAULT_MAX_BYTES = 2 * 1024**3
#: the environment variable that overrides it
MAX_BYTES_ENV = "CA_ENV_MAX_BYTES"

_SUFFIX = {"": 1, "K": 1024, "M": 1024**2, "G": 1024**3, "T": 1024**4}
_SIZE_RE = re.compile(r"\s*(\d+)\s*([KMGT]?)(?:i?B)?\s*", re.IGNORECASE)


class MemoryBoundError(ValueError):
    """An input asks for more memory than the bound allows; the message says what and how much."""


def parse_bytes(text: str) -> int:
    """``"512M"``, ``"4G"``, ``"1000000"`` -> bytes (suffixes are powers of 1024)."""
    m = _SIZE_RE.fullmatch(str(text))
    if not m:
        raise ValueError(f"a byte count must read like 4G, 512M or 1000000, got {text!r}")
    value = int(m[1]) * _SUFFIX[m[2].upper()]
    if value < 1:
        raise ValueError(f"a byte count must be positive, got {text!r}")
    return value


def max_bytes() -> int:
    """The bound in force: ``CA_ENV_MAX_BYTES`` if set, else :data:`DEFAULT_MAX_BYTES`."""
    text = os.environ.get(MAX_BYTES_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_BYTES
    try:
        return parse_bytes(text)
    except ValueError as err:
        raise MemoryBoundError(f"{MAX_BYTES_ENV}: {err}") from None


def format_bytes(n: int | float) -> str:
    """Bytes as a short human number (``3.2 GiB``)."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError  # pragma: no cover


def check_bytes(nbytes: int, what: str) -> None:
    """Raise :class:`MemoryBoundError` when ``what`` would take more than :func:`max_bytes`."""
    limit = max_bytes()
    if nbytes > limit:
        raise MemoryBoundError(
            f"{what} would take about {format_bytes(nbytes)}, over the memory bound of "
            f"{format_bytes(limit)} (raise it with {MAX_BYTES_ENV} or --max-bytes)"
        )


def read_capped(stream: IO[bytes], cap: int, what: str) -> bytes:
    """At most ``cap`` bytes of ``stream``; a longer stream raises :class:`MemoryBoundError`
    after reading ``cap + 1`` bytes (for files whose size cannot be known up front: pipes,
    ``/dev/zero``, zip members whose header lies)."""
    parts, size = [], 0
    while size <= cap:  # in pieces: read(n) would reserve all n bytes up front
        part = stream.read(min(1 << 20, cap + 1 - size))
        if not part:
            break
        parts.append(part)
        size += len(part)
    if size > cap:
        raise MemoryBoundError(f"{what} is larger than {format_bytes(cap)}, the most it may take")
    return b"".join(parts)
