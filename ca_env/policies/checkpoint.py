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
import struct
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


#: deepest nesting of arrays and objects a JSON member may have (the project's own are < 10 deep)
MAX_JSON_DEPTH = 64
# unrolled (a repeat of one character class per run of plain characters): an alternation repeated
# per character would keep a backtracking frame per character, gigabytes on a 60 MB string
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')


def json_depth(data: bytes) -> int:
    """How deeply ``data``'s arrays and objects nest, counted without parsing (strings skipped),
    so a ``[[[[...`` bomb is refused before the parser recurses into it."""
    bare = np.frombuffer(_JSON_STRING.sub(b'""', data), dtype=np.uint8)
    depth = deepest = 0
    for start in range(0, bare.size, 1 << 20):  # in pieces: the running sums stay small
        part = bare[start : start + (1 << 20)]
        steps = np.isin(part, (ord("["), ord("{"))).astype(np.int32) - np.isin(part, (ord("]"), ord("}")))
        running = depth + np.cumsum(steps, dtype=np.int64)
        if running.size:
            deepest, depth = max(deepest, int(running.max())), int(running[-1])
    return deepest


def _read_json(data: bytes | str, what: str) -> Any:
    """JSON text, refused in one line when it is not JSON or nests deeper than :data:`MAX_JSON_DEPTH`."""
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data
    depth = json_depth(raw)
    if depth > MAX_JSON_DEPTH:
        raise CheckpointError(f"{what} nests {depth} levels deep, more than the {MAX_JSON_DEPTH} allowed")
    try:
        return json.loads(raw.decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError) as err:
        raise CheckpointError(f"{what} is not JSON ({str(err)[:200]})") from None


def read_json_text(text: str | bytes, what: str) -> Any:
    """JSON from an untrusted file, its nesting bounded (:data:`MAX_JSON_DEPTH`): one
    :class:`CheckpointError` line for anything that is not JSON."""
    return _read_json(text, what)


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


#: longest text description read with ``ast.literal_eval`` (a shape or a count is a few bytes;
#: the parser takes some hundred times the text's size)
MAX_LITERAL_CHARS = 4096


def _literal(text: Any, what: str, path: Path) -> Any:
    if isinstance(text, list):  # SB3 writes a shape as a JSON list: parsed already, only sized here
        if len(text) > 32:
            raise CheckpointError(f"{path}: {what} has {len(text)} entries, more than 32")
        return text
    if not isinstance(text, str | int) or isinstance(text, bool):
        raise CheckpointError(f"{path}: {what} is described by a {type(text).__name__}, not text")
    text = str(text)
    if len(text) > MAX_LITERAL_CHARS:
        raise CheckpointError(
            f"{path}: {what} is described by {len(text)} characters, more than the {MAX_LITERAL_CHARS} allowed"
        )
    try:
        return ast.literal_eval(text)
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
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with zipfile.ZipFile(path) as archive:
            data = _read_data(archive, path)
            info = archive.getinfo("policy.pth")
            try:
                check_bytes(3 * info.file_size, f"{path}: weights 'policy.pth'")
            except MemoryBoundError as err:
                raise CheckpointError(str(err)) from None
            weights = _read_member(archive, "policy.pth", MAX_WEIGHTS_BYTES, path)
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
    state = load_torch_weights(weights, f"{path}: policy.pth")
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


def sb3_member(path: str | Path, name: str, cap: int | None = None) -> bytes:
    """One member of an SB3 zip (e.g. ``policy.optimizer.pth``), size-checked and read with a
    cap (``MAX_WEIGHTS_BYTES`` and the memory bound)."""
    path = Path(path)
    cap = MAX_WEIGHTS_BYTES if cap is None else cap
    try:
        with zipfile.ZipFile(path) as archive:
            if name not in archive.namelist():
                raise CheckpointError(f"{path}: no member {name!r}")
            try:
                check_bytes(3 * archive.getinfo(name).file_size, f"{path}: member {name!r}")
            except MemoryBoundError as err:
                raise CheckpointError(str(err)) from None
            return _read_member(archive, name, cap, path)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as err:
        raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from None


def sb3_plain_data(path: str | Path) -> dict[str, Any]:
    """The plain JSON values of an SB3 zip's ``data`` member (step counts, settings); the
    pickled fields stay unread text."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            return _read_data(archive, path)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, KeyError) as err:
        raise CheckpointError(f"{path}: unreadable checkpoint ({err})") from None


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


#: the dtype kinds an array of weights may have (bool, integers, floats): no objects, records,
#: strings or dates, whose unpickling builds Python objects per element or reads fields
_WEIGHT_KINDS = "biuf"


class _NotAnArray:
    """Stands for ``numpy.ndarray`` in a pickle: only ``_reconstruct`` may take it (calling
    ``ndarray(shape)`` directly would allocate whatever shape the pickle names)."""


def _plain_dtype(value: Any, what: str) -> np.dtype:
    if not isinstance(value, np.dtype) or value.kind not in _WEIGHT_KINDS or value.fields is not None:
        raise pickle.UnpicklingError(f"refused {what} {value!r} (only numeric arrays may be stored)")
    if value.subdtype is not None:
        raise pickle.UnpicklingError(f"refused sub-array dtype {value!r}")
    return value


def _shape_of(shape: Any, what: str) -> tuple[int, ...]:
    if not isinstance(shape, tuple) or len(shape) > 32 or not all(_is_int(n) and n >= 0 for n in shape):
        raise pickle.UnpicklingError(f"refused {what} {shape!r}")
    return shape


class _ArraysOnly(pickle._Unpickler):
    """Unpickles a (nested) dict of numeric numpy arrays and nothing else. Every global is
    replaced by a checked stand-in before anything calls it (any other global, the way a pickle
    runs code, is refused before it is looked up), and BUILD is admitted only on a dtype or an
    array being rebuilt, with the array's bytes counted against ``budget`` before numpy copies
    them: no object dtype, no declared size beyond its data (the pure-Python unpickler, so that
    BUILD can be checked: these files are a few hundred kB)."""

    ALLOWED = frozenset(
        {
            ("collections", "OrderedDict"),
            ("numpy", "dtype"),
            ("numpy", "ndarray"),
            ("numpy._core.numeric", "_frombuffer"),
            ("numpy.core.numeric", "_frombuffer"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy._core.multiarray", "scalar"),
            ("numpy.core.multiarray", "scalar"),
        }
    )

    def __init__(self, fh: Any, budget: int) -> None:
        super().__init__(fh)
        self.budget = budget
        dispatch: dict[int, Any] = dict(self.dispatch)
        dispatch[pickle.BUILD[0]] = _ArraysOnly._load_build
        self.dispatch = dispatch  # type: ignore[misc]

    def _spend(self, nbytes: int) -> None:
        self.budget -= nbytes
        if self.budget < 0:
            raise pickle.UnpicklingError(
                "the arrays hold more bytes than the file and the memory bound allow"
            )

    def _dtype(self, obj: Any, align: Any = False, copy: Any = True) -> np.dtype:
        if (
            not isinstance(obj, str)
            or len(obj) > 8
            or not isinstance(align, bool)
            or not isinstance(copy, bool)
        ):
            raise pickle.UnpicklingError(f"refused dtype({obj!r:.40})")
        try:
            made = np.dtype(obj, align=align, copy=copy)
        except (TypeError, ValueError) as err:
            raise pickle.UnpicklingError(f"refused dtype({obj!r}): {err}") from None
        return _plain_dtype(made, "dtype")

    def _reconstruct(self, cls: Any, shape: Any, code: Any) -> np.ndarray:
        if (
            cls is not _NotAnArray
            or not isinstance(code, bytes | str)
            or math.prod(_shape_of(shape, "shape")) > 0
        ):
            raise pickle.UnpicklingError("refused an array rebuilt other than numpy pickles it")
        try:
            from numpy._core.multiarray import _reconstruct
        except ImportError:  # numpy < 2
            from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]
        made: np.ndarray = _reconstruct(np.ndarray, shape, code)  # type: ignore[assignment]
        return made

    def _frombuffer(self, buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
        dtype = _plain_dtype(dtype, "dtype")
        shape = _shape_of(shape, "shape")
        raw = (
            bytes(buf.raw() if isinstance(buf, pickle.PickleBuffer) else buf)
            if isinstance(buf, bytes | bytearray | pickle.PickleBuffer)
            else None
        )
        if raw is None or len(raw) != math.prod(shape) * dtype.itemsize or order not in ("C", "F"):
            raise pickle.UnpicklingError(f"refused an array of shape {shape} whose data does not fit it")
        self._spend(len(raw))
        return np.frombuffer(raw, dtype=dtype).reshape(shape, order=order).copy(order="C")

    def _scalar(self, dtype: Any, data: Any = None) -> Any:
        dtype = _plain_dtype(dtype, "scalar dtype")
        if not isinstance(data, bytes) or len(data) != dtype.itemsize:
            raise pickle.UnpicklingError("refused a numpy scalar whose data does not fit its dtype")
        return np.frombuffer(data, dtype=dtype)[0]

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"refused global {module}.{name} (only numpy arrays may be stored)")
        if name == "OrderedDict":
            from collections import OrderedDict

            return OrderedDict
        stand_ins = {
            "dtype": self._dtype,
            "ndarray": _NotAnArray,
            "_frombuffer": self._frombuffer,
            "_reconstruct": self._reconstruct,
            "scalar": self._scalar,
        }
        return stand_ins[name]

    def _load_build(self) -> None:
        stack: list[Any] = self.stack  # type: ignore[attr-defined]
        state = stack.pop()
        inst = stack[-1]
        if isinstance(inst, np.dtype):
            if not (isinstance(state, tuple) and len(state) in (8, 9) and state[2:5] == (None, None, None)):
                raise pickle.UnpicklingError("refused the state of a dtype that is not a plain number type")
            try:
                inst.__setstate__(state)  # type: ignore[attr-defined]
            except (ValueError, TypeError, SystemError) as err:
                raise pickle.UnpicklingError(f"refused the state of a dtype ({err})") from None
            _plain_dtype(inst, "dtype")
        elif isinstance(inst, np.ndarray) and inst.size == 0 and inst.base is None:
            if not (isinstance(state, tuple) and len(state) == 5):
                raise pickle.UnpicklingError("refused the state of an array")
            _version, shape, dtype, fortran, raw = state
            shape = _shape_of(shape, "array shape")
            dtype = _plain_dtype(dtype, "array dtype")
            if not isinstance(raw, bytes) or len(raw) != math.prod(shape) * dtype.itemsize:
                raise pickle.UnpicklingError(f"refused an array of shape {shape} whose data does not fit it")
            if not isinstance(fortran, bool):
                raise pickle.UnpicklingError("refused the state of an array")
            self._spend(len(raw))
            try:
                inst.__setstate__(state)
            except (ValueError, TypeError, SystemError) as err:
                raise pickle.UnpicklingError(f"refused the state of an array ({err})") from None
        else:
            raise pickle.UnpicklingError(f"refused BUILD on {type(inst).__name__} (only arrays are stored)")


def read_arrays_pickle(path: Path, max_size: int = MAX_WEIGHTS_BYTES) -> Any:
    """A pickle of (nested dicts, lists and tuples of) numeric numpy arrays and plain values,
    read by :class:`_ArraysOnly`: no code runs, no object dtype, and the arrays' bytes are
    bounded by the file's size and ``CA_ENV_MAX_BYTES`` before numpy copies them."""
    from ca_env.core.limits import max_bytes

    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    size = path.stat().st_size
    if size > max_size:
        raise CheckpointError(f"{path}: larger than {max_size} bytes")
    try:
        check_bytes(4 * size, f"{path}: arrays")
        with path.open("rb") as fh:
            return _ArraysOnly(io.BytesIO(fh.read(size + 1)), budget=min(size, max_bytes())).load()
    except MemoryBoundError as err:
        raise CheckpointError(str(err)) from None
    except (
        pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
        SystemError, RecursionError, OverflowError, struct.error,
    ) as err:  # fmt: skip
        raise CheckpointError(f"{path}: not a plain dict of arrays ({str(err)[:200]})") from None


#: state files of an RLlib checkpoint's components (``Checkpointable.STATE_FILE_NAME`` + .pkl)
RLLIB_STATE_FILES = ("algorithm_state.pkl", "state.pkl", "module_state.pkl")


def read_rllib_state(path: str | Path, max_files: int = 256, max_depth: int = 8) -> dict[str, Any]:
    """The whole state of an RLlib checkpoint directory as ``Algorithm.set_state`` takes it (each
    component's state file, with a key per sub-component folder), every file read by the
    numeric-only unpickler: what ``restore_from_path`` gives, without unpickling any code. The
    ``class_and_ctor_args.pkl`` files (classes and constructor arguments: code) are never read;
    the algorithm is built from this run's own config instead."""
    root = Path(path)
    if not (root / "rllib_checkpoint.json").is_file():
        raise CheckpointError(f"{root}: not an RLlib checkpoint directory (no rllib_checkpoint.json in it)")
    budget = {"files": max_files, "bytes": MAX_WEIGHTS_BYTES}

    def component(folder: Path, depth: int) -> dict[str, Any]:
        if depth > max_depth:
            raise CheckpointError(f"{folder}: checkpoint folders nest more than {max_depth} deep")
        state: dict[str, Any] = {}
        for name in RLLIB_STATE_FILES:
            file = folder / name
            if file.is_symlink() or (file.exists() and not file.is_file()):
                raise CheckpointError(f"{file}: not a regular file")
            if not file.is_file():
                continue
            budget["files"] -= 1
            budget["bytes"] -= file.stat().st_size
            if budget["files"] < 0 or budget["bytes"] < 0:
                raise CheckpointError(
                    f"{root}: more state than {max_files} files / {MAX_WEIGHTS_BYTES} bytes"
                )
            part = read_arrays_pickle(file)
            if not isinstance(part, dict):
                raise CheckpointError(f"{file}: not a dict of state")
            state.update(part)
        for sub in sorted(folder.iterdir()):
            if sub.is_dir() and not sub.is_symlink():
                state[sub.name] = component(sub, depth + 1)
        return state

    return component(root, 0)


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
    state = read_arrays_pickle(weights_file)
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()
    ):
        raise CheckpointError(f"{weights_file}: not a dict of named arrays")
    bad = [k for k, v in state.items() if v.dtype.kind == "f" and not np.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{weights_file}: {bad[0]} holds NaN or infinite values")
    activation = str(meta.get("fcnet_activation", "tanh"))
    if activation not in RLLIB_ACTIVATIONS:
        raise CheckpointError(
            f"{config}: unknown fcnet_activation {activation!r} (one of {', '.join(RLLIB_ACTIVATIONS)})"
        )
    return meta, RLlibNetwork(dict(state), activation)


#: RLlib activation names the numpy forward pass knows
RLLIB_ACTIVATIONS = ("tanh", "relu", "linear")


# ----------------------------------------------------------------------------- torch archives
#: bytes per element of the storage types ``torch.save`` names in its pickle
_STORAGE_ITEMSIZE = {
    "DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2,
    "LongStorage": 8, "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1, "ByteStorage": 1,
    "BoolStorage": 1, "UntypedStorage": 1,
}  # fmt: skip
#: globals a weights file may name (anything else is refused before torch reads the file)
_TORCH_GLOBALS = frozenset(
    {
        ("collections", "OrderedDict"),
        ("torch._utils", "_rebuild_tensor_v2"),
        ("torch._utils", "_rebuild_tensor_v3"),
        ("torch._utils", "_rebuild_parameter"),
        *(("torch", name) for name in _STORAGE_ITEMSIZE),
        *(("torch", name) for name in ("float32", "float64", "float16", "bfloat16", "int64", "int32")),
    }
)
#: most bytes of a torch archive's pickle (``data.pkl``: names and shapes, a few kB here)
MAX_TORCH_PICKLE_BYTES = 16 * 1024**2


class _Inert:
    """What the dry pass builds in place of every object: accepts any state, holds nothing."""

    def __setstate__(self, state: Any) -> None:
        pass

    def __setitem__(self, key: Any, value: Any) -> None:
        pass

    def append(self, value: Any) -> None:
        pass

    def extend(self, values: Any) -> None:
        pass


@dataclass(frozen=True)
class _StorageRef:
    key: str
    itemsize: int
    numel: int


class _Global:
    """A global named by the pickle, never looked up: calling it records what a tensor would be."""

    def __init__(self, module: str, name: str, tensors: list[tuple[Any, ...]]) -> None:
        self.module, self.name, self.tensors = module, name, tensors

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.name in ("_rebuild_tensor_v2", "_rebuild_tensor_v3"):
            self.tensors.append(args[:4])
        return _Inert()


class _DryTorchPickle(pickle.Unpickler):
    """Reads a torch archive's ``data.pkl`` without resolving any global or reading any storage:
    collects each storage's declared size and each tensor's (storage, offset, size, stride)."""

    def __init__(self, fh: Any, where: str) -> None:
        super().__init__(fh)
        self.where = where
        self.storages: list[_StorageRef] = []
        self.tensors: list[tuple[Any, ...]] = []

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _TORCH_GLOBALS:
            raise CheckpointError(
                f"{self.where} is not plain weights (refused global {module}.{name}: only tensors may be stored)"
            )
        return _Global(module, name, self.tensors)

    def persistent_load(self, pid: Any) -> Any:
        if not (
            isinstance(pid, tuple)
            and len(pid) == 5
            and pid[0] == "storage"
            and isinstance(pid[1], _Global)
            and pid[1].name in _STORAGE_ITEMSIZE
            and isinstance(pid[2], str)
            and _is_int(pid[4])
            and pid[4] >= 0
        ):
            raise CheckpointError(f"{self.where}: a storage reference that torch.save does not write")
        ref = _StorageRef(pid[2], _STORAGE_ITEMSIZE[pid[1].name], pid[4])
        self.storages.append(ref)
        return ref


def _contiguous_strides(size: tuple[int, ...]) -> tuple[int, ...]:
    strides, step = [], 1
    for n in reversed(size):
        strides.append(step)
        step *= max(n, 1)
    return tuple(reversed(strides))


def check_torch_archive(blob: bytes, where: str) -> int:
    """Refuse a ``torch.save`` archive that would make ``torch.load`` allocate more than the file
    holds or hand out views that are not plain weights, before torch reads it: members must be
    stored (not deflated: torch.save never compresses, and an inflated record is unbounded), every
    storage exactly the bytes of its record, every tensor a contiguous, non-overlapping view of
    its storage (no stride 0). Returns the total element count of the tensors."""
    if not zipfile.is_zipfile(io.BytesIO(blob)):
        raise CheckpointError(
            f"{where}: not a torch zip archive (the format torch.save has written since 1.6)"
        )
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as archive:
            infos = archive.infolist()
            for info in infos:
                if info.compress_type != zipfile.ZIP_STORED or info.compress_size != info.file_size:
                    raise CheckpointError(
                        f"{where}: member {info.filename!r} is compressed (torch.save stores its records "
                        "as they are; an inflated record could outgrow the file)"
                    )
            pickles = [i for i in infos if i.filename.endswith("/data.pkl") and i.filename.count("/") == 1]
            if len(pickles) != 1:
                raise CheckpointError(f"{where}: not a torch archive (no single <name>/data.pkl)")
            root = pickles[0].filename[: -len("data.pkl")]
            if pickles[0].file_size > MAX_TORCH_PICKLE_BYTES:
                raise CheckpointError(f"{where}: its pickle is larger than {MAX_TORCH_PICKLE_BYTES} bytes")
            dry = _DryTorchPickle(io.BytesIO(archive.read(pickles[0])), where)
            try:
                dry.load()
            except CheckpointError:
                raise
            except Exception as err:  # noqa: BLE001 - a damaged pickle fails in many ways
                raise CheckpointError(
                    f"{where}: unreadable torch pickle ({type(err).__name__}: {err})"
                ) from None
            sizes = {i.filename: i.file_size for i in infos}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError) as err:
        raise CheckpointError(f"{where}: unreadable torch archive ({err})") from None
    declared: dict[str, _StorageRef] = {}
    for ref in dry.storages:
        record = f"{root}data/{ref.key}"
        if record not in sizes:
            raise CheckpointError(f"{where}: storage {ref.key!r} has no record in the archive")
        if sizes[record] != ref.numel * ref.itemsize:
            raise CheckpointError(
                f"{where}: storage {ref.key!r} declares {ref.numel * ref.itemsize} bytes but its record "
                f"holds {sizes[record]} (a larger storage would be uninitialised memory)"
            )
        declared[ref.key] = ref
    total = 0
    for args in dry.tensors:
        storage, offset, size, stride = (tuple(args) + (None,) * 4)[:4]
        if not (
            isinstance(storage, _StorageRef)
            and _is_int(offset)
            and offset >= 0
            and isinstance(size, tuple)
            and isinstance(stride, tuple)
            and len(size) == len(stride)
            and all(_is_int(n) and n >= 0 for n in size + stride)
        ):
            raise CheckpointError(f"{where}: a tensor record that torch.save does not write")
        numel = math.prod(size)
        kept = tuple(s for n, s in zip(size, stride, strict=True) if n > 1)
        wanted = tuple(s for n, s in zip(size, _contiguous_strides(size), strict=True) if n > 1)
        if numel and kept != wanted:
            raise CheckpointError(
                f"{where}: a tensor of size {list(size)} has strides {list(stride)}: not a plain "
                "contiguous array of weights (a stride-0 or overlapping view)"
            )
        if numel and offset + numel > storage.numel:
            raise CheckpointError(f"{where}: a tensor of size {list(size)} runs past its storage")
        total += numel
    return total


def load_torch_weights(blob: bytes, where: str) -> Any:
    """``torch.load(..., weights_only=True)`` of ``blob`` after :func:`check_torch_archive`, with
    the loaded tensors checked again (contiguous, finite): a file of NaN or infinite weights is
    refused here, in one line, not when a policy built from it acts."""
    import torch

    numel = check_torch_archive(blob, where)
    try:
        check_bytes(16 * numel, f"{where}: weights ({numel} numbers)")
    except MemoryBoundError as err:
        raise CheckpointError(str(err)) from None
    try:
        state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds on damaged or pickled-code weights
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(f"{where}: not plain weights ({type(err).__name__}: {first[:200]})") from None
    _check_tensors(state, where)
    return state


def _check_tensors(value: Any, where: str, name: str = "", depth: int = 0) -> None:
    import torch

    if depth > 16:
        raise CheckpointError(f"{where}: nested more than 16 levels deep")
    if isinstance(value, torch.Tensor):
        if value.layout != torch.strided or not value.is_contiguous():
            raise CheckpointError(f"{where}: tensor {name or '?'} is not a plain contiguous array")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"{where}: tensor {name or '?'} holds NaN or infinite values")
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_tensors(v, where, f"{name}.{k}" if name else str(k), depth + 1)
    elif isinstance(value, list | tuple):
        for k, v in enumerate(value):
            _check_tensors(v, where, f"{name}[{k}]", depth + 1)
