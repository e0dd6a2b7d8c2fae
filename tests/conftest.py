"""Shared test settings: hypothesis profiles sized for a 2-core CI box."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

# The compiled kernels take ~10 s to compile on first use, so no per-example deadline; the
# "ci" profile is derandomized so a red build can be replayed exactly.
settings.register_profile(
    "dev",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "ci",
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))
