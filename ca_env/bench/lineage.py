"""How a policy on the board was made: handwritten, learned from scratch, or seeded.

A learned controller that starts from a rule set (its initial population, weights or data) is
``seeded``; one that starts from nothing is ``from_scratch``; the rule sets and the trivial
baselines are ``handwritten``. The board shows it so a reader can tell what an algorithm learns
on this environment by itself (``ca-env bench show --json``: ``lineage``).

Where it comes from: a JSON sidecar beside the policy file (``NAME.json`` for ``NAME.rules`` or
``NAME.zip``), read as data. A sidecar with a ``lineage`` object is taken as it is (checked);
otherwise it is derived from what the shipping scripts record (``train/evolve.py``'s ``config``,
the training scripts' ``train_config``). A file with no sidecar is ``unknown``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

#: the kinds of lineage
KINDS = ("handwritten", "from_scratch", "seeded", "unknown")
#: policies named on the board without a file: written by hand
HANDWRITTEN = (
    "five",
    "eight",
    "twentytwo",
    "eight_rulesmd",
    "twentytwo_without_a5",
    "switch",
    "random",
    "stay",
)
#: largest sidecar read (the shipped ones are a few KiB to 100 KiB)
MAX_SIDECAR_BYTES = 4 * 1024**2


def _empty(kind: str) -> dict[str, Any]:
    return {
        "kind": kind,
        "seeded_from": [],
        "algorithm": None,
        "budget": None,
        "train_tasks": [],
        "training_seed": None,
    }


def _sidecar(spec: str) -> dict[str, Any] | None:
    path = Path(spec)
    side = path.with_suffix(".json")
    if path.suffix == ".json" or not side.is_file() or side.stat().st_size > MAX_SIDECAR_BYTES:
        return None
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    return data if isinstance(data, dict) else None


def lineage_of(spec: str) -> dict[str, Any]:
    """The lineage of the policy a board spec names (a reference name or a file path)."""
    if spec in HANDWRITTEN:
        return {**_empty("handwritten"), "algorithm": "handwritten"}
    side = _sidecar(spec)
    if side is None:
        path = Path(spec)
        parts = path.parts
        if path.suffix == ".rules" and len(parts) >= 2 and parts[-2] == "rules":
            return {**_empty("handwritten"), "algorithm": "handwritten"}  # the project's rules/ folder
        return _empty("unknown")
    if isinstance(side.get("lineage"), dict):
        given = side["lineage"]
        out = {**_empty("unknown"), **{k: given[k] for k in _empty("unknown") if k in given}}
        if out["kind"] not in KINDS:
            out["kind"] = "unknown"
        return out
    config = side.get("config")
    if isinstance(config, dict):  # train/evolve.py
        seeded = [s for s in str(config.get("init") or "").split(",") if s]
        if config.get("init_eight"):
            seeded.append("eight")
        tasks = config.get("tasks") or config.get("shapes") or ""
        return {
            "kind": "seeded" if seeded else "from_scratch",
            "seeded_from": seeded,
            "algorithm": "train/evolve.py (mu + lambda evolution of lookup tables)",
            "budget": {
                "candidate_evaluations": side.get("evaluations"),
                "module_updates": side.get("module_updates"),
            },
            "train_tasks": [t for t in str(tasks).split(",") if t],
            "training_seed": config.get("seed"),
        }
    train = side.get("train_config")
    if isinstance(train, dict):  # the RL training scripts (train/*.py)
        kwargs = side.get("env_kwargs") if isinstance(side.get("env_kwargs"), dict) else {}
        task = (
            f"{train.get('env_id', side.get('env_id'))} {kwargs.get('shape', train.get('shape', ''))}".strip()
        )
        return {
            "kind": "from_scratch",
            "seeded_from": [],
            "algorithm": str(side.get("algo") or train.get("exp_name") or "unknown"),
            "budget": {"agent_steps": side.get("num_timesteps")},
            "train_tasks": [task],
            "training_seed": train.get("seed"),
        }
    return _empty("unknown")
