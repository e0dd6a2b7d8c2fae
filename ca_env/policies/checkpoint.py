"""The learned-checkpoint format, read and written in this one place.

A checkpoint is the stable-baselines3 zip plus a member ``ca_env.json`` (and the same JSON
beside it as ``<name>.json``) holding the algorithm, the env kwargs the network was trained on
and the whole training config, so :mod:`ca_env.policies.learned` can rebuild the exact
observation encoding. A plain ``model.save()`` zip (no ``ca_env.json`` inside) is read with the
``<name>.json`` beside it, which needs only ``env_kwargs.obs_range`` (and ``num_states``,
``shield``, ``algo`` where they differ from the defaults).

Nothing here unpickles: a checkpoint is untrusted input (SB3's own ``load`` unpickles the zip's
``data`` member, so a crafted zip runs code). :func:`read_sb3_zip` reads the network's layout from
the readable parts of ``data`` (SB3 stores a text description beside every pickled field) and the
weights with ``torch.load(..., weights_only=True)``; every member is size-checked before it is
inflated. An RLlib checkpoint directory (``train/rllib_ppo.py``) keeps its weights as a pickle of
numpy arrays: :func:`read_rllib_checkpoint` reads it with an unpickler that admits numpy arrays
and nothing else, so no code in it can run.
"""

from __future__ import annotations

import ast
import io
import json
import math
import pickle
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ca_env.core.limits import MemoryBoundError, check_bytes, read_capped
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


#: most bytes of a JSON member (``ca_env.json``, ``data``) inflated before parsing
MAX_JSON_BYTES = 64 * 1024**2
#: SB3 policy classes rebuilt without unpickling: module -> class name -> algorithm
POLICY_CLASSES = {
    "stable_baselines3.common.policies": {"ActorCriticPolicy": "ppo"},
    "sb3_contrib.common.maskable.policies": {"MaskableActorCriticPolicy": "maskable_ppo"},
}
#: activations an MLP policy may name (torch.nn.modules.activation.<name>)
ACTIVATIONS = ("Tanh", "ReLU", "LeakyReLU", "ELU", "GELU", "SiLU", "Sigmoid", "Softplus", "Mish")
#: policy_kwargs keys that leave an MLP policy's forward pass rebuildable from its weights
_INERT_POLICY_KWARGS = {
    "net_arch", "activation_fn", "ortho_init", "optimizer_class", "optimizer_kwargs",
    "share_features_extractor", "normalize_images", "features_extractor_class",
    "features_extractor_kwargs",
}  # fmt: skip


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: names the file and what is wrong."""


def _read_member(archive: zipfile.ZipFile, name: str, cap: int, path: Path) -> bytes:
    """One member, refused from its declared size before inflating and read with a cap (the
    declared size may lie)."""
    size = archive.getinfo(name).file_size
    what = f"{path}: member {name!r}"
    if size > cap:
        raise CheckpointError(f"{what} inflates to {size} bytes, more than the {cap} it may take")
    try:
        with archive.open(name) as stream:
            return read_capped(stream, cap, what)
    except MemoryBoundError as err:
        raise CheckpointError(str(err)) from None


def _read_json(data: bytes, what: str) -> Any:
    try:
        return json.loads(data.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise CheckpointError(f"{what} is not JSON ({err})") from None


def read_checkpoint_config(path: str | Path) -> dict[str, Any]:
    """The ``ca_env.json`` of a checkpoint (inside the zip, else beside it as ``<name>.json`` for
    a plain SB3 zip), checked for the keys a policy needs."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path}: not a zip archive (an SB3 checkpoint is a .zip written by model.save)"
        )
    sidecar = path.with_suffix(".json")
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if "data" not in names or "policy.pth" not in names:
                raise CheckpointError(f"{path}: not an SB3 checkpoint (no 'data' / 'policy.pth' member)")
            if CONFIG_MEMBER in names:
                what = f"{path}: {CONFIG_MEMBER}"
                meta = _read_json(_read_member(archive, CONFIG_MEMBER, MAX_JSON_BYTES, path), what)
            elif sidecar.is_file():
                what = f"{sidecar} (the settings of the plain SB3 zip {path.name})"
                if sidecar.stat().st_size > MAX_JSON_BYTES:
                    raise CheckpointError(f"{what}: larger than {MAX_JSON_BYTES} bytes")
                meta = _read_json(sidecar.read_bytes(), what)
                if isinstance(meta, dict):
                    meta = {"format": CHECKPOINT_FORMAT, **meta}
                    if "algo" not in meta:
                        meta["algo"] = _algo_of(_read_data(archive, path), path)
            else:
                raise CheckpointError(
                    f"{path}: no {CONFIG_MEMBER} inside (missing config; written by train/ with "
                    "ca_env.policies.checkpoint.write_checkpoint_meta), and no "
                    f"{sidecar.name} beside it: for a plain SB3 zip write the env settings it was "
                    f'trained on there, e.g. {{"env_kwargs": {{"obs_range": 1}}, "shield": "none"}}'
                )
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as err:
        raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{what} must be a JSON object, got {type(meta).__name__}")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: {CONFIG_MEMBER} has format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    if not isinstance(meta.get("algo"), str) or meta["algo"] not in ALGORITHMS:
        raise CheckpointError(
            f"{path}: unknown algorithm {meta.get('algo')!r} (one of {', '.join(ALGORITHMS)})"
        )
    return check_policy_meta(meta, path)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class Sb3Network:
    """What an SB3 zip says about its actor-critic MLP, read without unpickling anything."""

    policy_module: str  # e.g. "sb3_contrib.common.maskable.policies"
    policy_class: str  # e.g. "MaskableActorCriticPolicy"
    obs_shape: tuple[int, ...]
    obs_dtype: str
    n_actions: int  # -1 when the action space is not Discrete
    action_space_type: str  # e.g. "gymnasium.spaces.discrete.Discrete"
    activation: str  # a name in ACTIVATIONS
    state_dict: dict[str, Any]  # the policy's tensors (torch.load weights_only=True)


_TYPE_RE = re.compile(r"<class '([\w.]+)'>")
_METHOD_RE = re.compile(r"<function (\w+)\.__init__ at ")


def _read_data(archive: zipfile.ZipFile, path: Path) -> dict[str, Any]:
    data = _read_json(_read_member(archive, "data", MAX_JSON_BYTES, path), f"{path}: member 'data'")
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: member 'data' must be a JSON object, got {type(data).__name__}")
    return data


def _described(data: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    """The text description SB3 keeps of a pickled field (never the pickle itself)."""
    value = data.get(key)
    if not isinstance(value, dict):
        raise CheckpointError(f"{path}: member 'data' lacks a description of {key!r}")
    return value


def _literal(text: Any, what: str, path: Path) -> Any:
    try:
        return ast.literal_eval(str(text))
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        raise CheckpointError(f"{path}: cannot read {what} {str(text)[:80]!r}") from None


def _policy_class_of(data: dict[str, Any], path: Path) -> tuple[str, str]:
    desc = _described(data, "policy_class", path)
    module = str(desc.get("__module__", ""))
    m = _METHOD_RE.match(str(desc.get("__init__", "")))
    name = m[1] if m else ""
    if name not in POLICY_CLASSES.get(module, {}):
        known = ", ".join(f"{mod}.{c}" for mod, cs in POLICY_CLASSES.items() for c in cs)
        raise CheckpointError(
            f"{path}: policy class {module}.{name or '?'} cannot be rebuilt without unpickling "
            f"(supported: {known})"
        )
    return module, name


def _algo_of(data: dict[str, Any], path: Path) -> str:
    module, name = _policy_class_of(data, path)
    return POLICY_CLASSES[module][name]


def read_sb3_zip(path: str | Path) -> Sb3Network:
    """The network of an SB3 PPO / MaskablePPO zip, without unpickling: the layout from the
    text descriptions in ``data``, the weights from ``policy.pth`` loaded with
    ``weights_only=True``. Anything that would need the pickles raises CheckpointError."""
    import torch

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            data = _read_data(archive, path)
            info = archive.getinfo("policy.pth")
            try:
                check_bytes(3 * info.file_size, f"{path}: weights 'policy.pth'")
            except MemoryBoundError as err:
                raise CheckpointError(str(err)) from None
            weights = _read_member(archive, "policy.pth", max(info.file_size, 1), path)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, KeyError) as err:
        raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from None
    module, name = _policy_class_of(data, path)
    obs = _described(data, "observation_space", path)
    if _TYPE_RE.fullmatch(str(obs.get(":type:", ""))) is None or "Box" not in str(obs.get(":type:")):
        raise CheckpointError(f"{path}: observation space {obs.get(':type:')} is not a Box")
    shape = _literal(obs.get("_shape", obs.get("shape")), "observation shape", path)
    if not isinstance(shape, list | tuple) or not all(_is_int(d) and d >= 1 for d in shape):
        raise CheckpointError(f"{path}: observation shape {shape!r} is not a tuple of sizes")
    act = _described(data, "action_space", path)
    m = _TYPE_RE.fullmatch(str(act.get(":type:", "")))
    act_type = m[1] if m else "?"
    n_actions = -1
    if act_type.endswith(".Discrete"):
        n_actions = _literal(act.get("n"), "action count", path)
        if not _is_int(n_actions) or n_actions < 1:
            raise CheckpointError(f"{path}: action count {n_actions!r} is not a positive integer")
    kwargs = data.get("policy_kwargs", {})
    if not isinstance(kwargs, dict):
        raise CheckpointError(f"{path}: policy_kwargs is not described")
    extra = set(kwargs) - _INERT_POLICY_KWARGS - {":type:", ":serialized:"}
    if extra:
        raise CheckpointError(f"{path}: policy_kwargs {sorted(extra)} cannot be rebuilt without unpickling")
    extractor = str(kwargs.get("features_extractor_class", "FlattenExtractor"))
    if "FlattenExtractor" not in extractor:
        raise CheckpointError(
            f"{path}: features extractor {extractor} is not supported (only FlattenExtractor)"
        )
    activation = "Tanh"  # SB3's default for actor-critic policies
    if "activation_fn" in kwargs:
        m = _TYPE_RE.fullmatch(str(kwargs["activation_fn"]))
        activation = m[1].rpartition(".")[2] if m and m[1].startswith("torch.nn.") else ""
        if activation not in ACTIVATIONS:
            raise CheckpointError(
                f"{path}: activation {kwargs['activation_fn']} is not one of {', '.join(ACTIVATIONS)}"
            )
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds on damaged or pickled-code weights
        raise CheckpointError(
            f"{path}: policy.pth is not plain weights ({type(err).__name__}: {str(err)[:200]})"
        ) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: policy.pth is not a state dict of tensors")
    return Sb3Network(
        policy_module=module,
        policy_class=name,
        obs_shape=tuple(shape),
        obs_dtype=str(obs.get("dtype", "float32")),
        n_actions=n_actions,
        action_space_type=act_type,
        activation=activation,
        state_dict=state,
    )


def write_checkpoint_meta(path: str | Path, meta: dict[str, Any]) -> Path:
    """Add ``meta`` as the ``ca_env.json`` member of the SB3 zip at ``path``, and beside it as
    ``<name>.json`` (what :func:`read_checkpoint_config` reads back)."""
    path = Path(path)
    text = json.dumps({"format": CHECKPOINT_FORMAT, **meta}, indent=2, sort_keys=True)
    with zipfile.ZipFile(path, "a") as archive:
        archive.writestr(CONFIG_MEMBER, text)
    path.with_suffix(".json").write_text(text + "\n", encoding="utf-8")
    return path


def check_policy_meta(meta: dict[str, Any], path: Path) -> dict[str, Any]:
    """The settings every learned policy needs (observation range, states, shield, sampling),
    checked alike for SB3 zips and RLlib directories."""
    kwargs = meta.get("env_kwargs")
    if not isinstance(kwargs, dict) or not _is_int(kwargs.get("obs_range")) or kwargs["obs_range"] < 1:
        raise CheckpointError(f"{path}: {CONFIG_MEMBER} lacks an integer env_kwargs.obs_range >= 1")
    if kwargs["obs_range"] > 64:
        raise CheckpointError(
            f"{path}: env_kwargs.obs_range {kwargs['obs_range']} is out of range (at most 64)"
        )
    if not _is_int(kwargs.get("num_states", 1)) or not 1 <= kwargs.get("num_states", 1) <= 64:
        raise CheckpointError(f"{path}: env_kwargs.num_states must be an integer in 1..64")
    if not isinstance(meta.get("deterministic", True), bool):
        raise CheckpointError(
            f"{path}: deterministic must be true or false, got {meta.get('deterministic')!r}"
        )
    margin = meta.get("stay_margin", 0.0)
    if isinstance(margin, bool) or not isinstance(margin, int | float) or not math.isfinite(margin):
        raise CheckpointError(f"{path}: stay_margin must be a finite number, got {margin!r}")
    if not isinstance(meta.get("shield", "none"), str) or meta.get("shield", "none") not in SHIELDS:
        raise CheckpointError(f"{path}: unknown shield {meta.get('shield')!r} (one of {', '.join(SHIELDS)})")
    return meta


#: the "algo" key of an RLlib checkpoint's ca_env.json (train/rllib_ppo.py)
RLLIB_ALGO = "rllib_ppo"
#: where RLlib (new API stack) keeps the shared module's weights inside a checkpoint directory
RLLIB_MODULE_STATE = Path("learner_group", "learner", "rl_module", "shared", "module_state.pkl")
#: the largest weights file read (a module of this project is a few hundred kB)
MAX_WEIGHTS_BYTES = 256 * 1024**2


class _ArraysOnly(pickle.Unpickler):
    """Unpickles a (nested) dict of numpy arrays and nothing else: any other global, the way a
    pickle runs code, is refused before it is looked up."""

    ALLOWED = frozenset(
        {
            ("collections", "OrderedDict"),
            ("numpy", "dtype"),
            ("numpy", "ndarray"),
            ("numpy._core.numeric", "_frombuffer"),
            ("numpy.core.numeric", "_frombuffer"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "_reconstruct"),
        }
    )

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"refused global {module}.{name} (only numpy arrays may be stored)")
        return super().find_class(module, name)


@dataclass(frozen=True)
class RLlibNetwork:
    """An RLlib PPO module's actor, read without running any code from the checkpoint."""

    weights: dict[str, np.ndarray]  # the shared module's state: "encoder.actor_encoder...", "pi..."
    activation: str  # RLlib's fcnet_activation, e.g. "tanh"


def read_rllib_checkpoint(path: str | Path) -> tuple[dict[str, Any], RLlibNetwork]:
    """The settings and actor weights of a checkpoint directory written by train/rllib_ppo.py."""
    path = Path(path)
    if not (path / "rllib_checkpoint.json").is_file():
        raise CheckpointError(f"{path}: not an RLlib checkpoint directory (no rllib_checkpoint.json in it)")
    config = path / CONFIG_MEMBER
    if not config.is_file():
        raise CheckpointError(
            f"{path}: no {CONFIG_MEMBER} in the checkpoint directory (train/rllib_ppo.py writes it; "
            'for another RLlib checkpoint write {"algo": "rllib_ppo", "env_kwargs": {"obs_range": 1}} there)'
        )
    if config.stat().st_size > MAX_JSON_BYTES:
        raise CheckpointError(f"{config}: larger than {MAX_JSON_BYTES} bytes")
    meta = _read_json(config.read_bytes(), str(config))
    if not isinstance(meta, dict):
        raise CheckpointError(f"{config} must be a JSON object, got {type(meta).__name__}")
    if meta.get("algo", RLLIB_ALGO) != RLLIB_ALGO:
        raise CheckpointError(
            f"{config}: algo {meta.get('algo')!r} is not an RLlib algorithm ({RLLIB_ALGO!r})"
        )
    meta = check_policy_meta({"format": CHECKPOINT_FORMAT, "algo": RLLIB_ALGO, **meta}, config)
    env = meta.get("rllib_env_config", {})
    if isinstance(env, dict) and env.get("observation", "flat") not in ("flat", "masked"):
        raise CheckpointError(f"{config}: unknown observation layout {env.get('observation')!r}")
    weights_file = path / RLLIB_MODULE_STATE
    if not weights_file.is_file():
        raise CheckpointError(f"{path}: no {RLLIB_MODULE_STATE} (the shared module's weights)")
    if weights_file.stat().st_size > MAX_WEIGHTS_BYTES:
        raise CheckpointError(f"{weights_file}: larger than {MAX_WEIGHTS_BYTES} bytes")
    try:
        with weights_file.open("rb") as fh:
            state = _ArraysOnly(fh).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as err:
        raise CheckpointError(f"{weights_file}: not a plain dict of arrays ({err})") from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()
    ):
        raise CheckpointError(f"{weights_file}: not a dict of named arrays")
    activation = str(meta.get("fcnet_activation", "tanh"))
    if activation not in RLLIB_ACTIVATIONS:
        raise CheckpointError(
            f"{config}: unknown fcnet_activation {activation!r} (one of {', '.join(RLLIB_ACTIVATIONS)})"
        )
    return meta, RLlibNetwork(dict(state), activation)


#: RLlib activation names the numpy forward pass knows
RLLIB_ACTIVATIONS = ("tanh", "relu", "linear")
