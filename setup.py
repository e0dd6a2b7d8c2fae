"""Package discovery (the rest of the metadata is in pyproject.toml).

setuptools' ``packages.find`` in pyproject cannot add a package from another folder, and the
rule files live in ``rules/`` (beside their tools and README) but install as ``ca_env.rulesets``;
``ca_env.bench.courses`` is a folder of course maps (package data, no ``__init__.py``), and the
committed board's database (``leaderboard/results.sqlite``) installs as ``ca_env/board/`` so that
``ca-env bench submit`` ranks against it without a checkout.
"""

from setuptools import find_packages, setup

setup(
    packages=[
        *find_packages(include=["ca_env", "ca_env.*"]),
        "ca_env.bench.courses",
        "ca_env.rulesets",
        "ca_env.board",
    ],
    package_dir={"ca_env.rulesets": "rules", "ca_env.board": "leaderboard"},
)
