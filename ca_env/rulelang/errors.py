"""The one error type of the rule language: where in which file, and what is wrong."""

from __future__ import annotations


class RuleFileError(ValueError):
    """A malformed rule file; ``str()`` is ``file:line:col: message``."""

    def __init__(self, source: str, line: int, col: int, message: str) -> None:
        super().__init__(f"{source}:{line}:{col}: {message}")
        self.source, self.line, self.col, self.message = source, line, col, message
