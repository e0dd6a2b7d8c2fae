"""The learned-checkpoint format, read and written in this one place.

A checkpoint is the stable-baselines3 zip plus a member ``ca_env.json`` (and the same JSON
beside it as ``<name>.json``) holding the algorithm, the env kwargs the network was trained on
and the whole training config, so :mod:`ca_env.policies.learned` can rebuild the exact
observation encoding.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

from ca_env.core.local import SHIELDS

#: name of the JSON member inside the SB3 zip
CONFIG_MEMBER = "ca_env.json"
#: value of its "format" key
CHECKPOINT_FORMAT = "ca_env-learned-v1"
#: algorithm name in the JSON -> (module, class)
ALGORITHMS = {
    "ppo": ("stable_baselines3", "PPO"),
    "maskable_ppo": ("sb3_contrib", "MaskablePPO"),
}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: names the file and what is wrong."""


def read_checkpoint_config(path: str | Path) -> dict[str, Any]:
    """The ``ca_env.json`` of a checkpoint, checked for the keys a policy needs."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path}: not a zip archive (an SB3 checkpoint is a .zip written by model.save)"
        )
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if CONFIG_MEMBER not in names:
                raise CheckpointError(
                    f"{path}: no {CONFIG_MEMBER} inside (missing config; written by train/ with ca_env.policies.checkpoint.write_checkpoint_meta)"
                )
            if "data" not in names or "policy.pth" not in names:
                raise CheckpointError(f"{path}: not an SB3 checkpoint (no 'data' / 'policy.pth' member)")
            meta = json.loads(archive.read(CONFIG_MEMBER).decode("utf-8"))
    except (zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: {CONFIG_MEMBER} has format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    if meta.get("algo") not in ALGORITHMS:
        raise CheckpointError(
            f"{path}: unknown algorithm {meta.get('algo')!r} (one of {', '.join(ALGORITHMS)})"
        )
    kwargs = meta.get("env_kwargs")
    if (
        not isinstance(kwargs, dict)
        or not isinstance(kwargs.get("obs_range"), int)
        or kwargs["obs_range"] < 1
    ):
        raise CheckpointError(f"{path}: {CONFIG_MEMBER} lacks an integer env_kwargs.obs_range >= 1")
    if not isinstance(kwargs.get("num_states", 1), int) or kwargs.get("num_states", 1) < 1:
        raise CheckpointError(f"{path}: env_kwargs.num_states must be an integer >= 1")
    if not isinstance(meta.get("deterministic", True), bool):
        raise CheckpointError(
            f"{path}: deterministic must be true or false, got {meta.get('deterministic')!r}"
        )
    if not isinstance(meta.get("stay_margin", 0.0), int | float):
        raise CheckpointError(f"{path}: stay_margin must be a number, got {meta.get('stay_margin')!r}")
    if meta.get("shield", "none") not in SHIELDS:
        raise CheckpointError(f"{path}: unknown shield {meta.get('shield')!r} (one of {', '.join(SHIELDS)})")
    return meta


def write_checkpoint_meta(path: str | Path, meta: dict[str, Any]) -> Path:
    """Add ``meta`` as the ``ca_env.json`` member of the SB3 zip at ``path``, and beside it as
    ``<name>.json`` (what :func:`read_checkpoint_config` reads back)."""
    path = Path(path)
    text = json.dumps({"format": CHECKPOINT_FORMAT, **meta}, indent=2, sort_keys=True)
    with zipfile.ZipFile(path, "a") as archive:
        archive.writestr(CONFIG_MEMBER, text)
    path.with_suffix(".json").write_text(text + "\n", encoding="utf-8")
    return path
