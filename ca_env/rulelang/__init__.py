"""The rule language: plain-text rule sets that read like the paper's figures.

:mod:`.language` parses and validates a ``.rules`` file against the physics,
:mod:`.compile` turns the rules into the tables the core runs. The format is described in
:mod:`ca_env.rulelang.language` and ``docs/ARCHITECTURE.md``.
"""

from ca_env.rulelang.compile import compile_tables
from ca_env.rulelang.errors import RuleFileError
from ca_env.rulelang.language import BUILTIN_RULE_SETS, Rule, RuleSet, load_rules, parse_rules

__all__ = [
    "BUILTIN_RULE_SETS",
    "Rule",
    "RuleFileError",
    "RuleSet",
    "compile_tables",
    "load_rules",
    "parse_rules",
]
