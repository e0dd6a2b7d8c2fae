"""Every controller behind one interface: rule sets, baselines, learned networks, lookup tables.

:mod:`.base` (the Policy interface), :mod:`.rulesets` (a rule file as a policy),
:mod:`.switching` (8-rule moves until an obstacle, then the 22-rule set), :mod:`.learned`
(SB3 checkpoints), :mod:`.checkpoint` (their format), :mod:`.table` (a 3x3 policy as a lookup
table and a rule file), :mod:`.registry` (policies by name or file) and :mod:`.runner` (the
paper's exact round-robin semantics for any policy).
"""

from ca_env.policies.base import Decision, Policy, RandomLegalPolicy, StayPolicy
from ca_env.policies.registry import POLICY_LOADERS, make_policy
from ca_env.policies.rulesets import RulePolicy
from ca_env.policies.runner import PolicyRunner

__all__ = [
    "POLICY_LOADERS",
    "Decision",
    "Policy",
    "PolicyRunner",
    "RandomLegalPolicy",
    "RulePolicy",
    "StayPolicy",
    "make_policy",
]
