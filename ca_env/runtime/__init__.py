"""A message-passing runtime for the rule sets: modules as actors that only talk to neighbours.

See ``docs/runtime.md``. Entry points: :func:`ca_env.runtime.runner.run_messages` (one run) and
:func:`ca_env.runtime.cli.simulate_messages` (what ``ca-env simulate --runtime messages`` calls).
"""

from ca_env.runtime.runner import RunConfig, run_messages

__all__ = ["RunConfig", "run_messages"]
