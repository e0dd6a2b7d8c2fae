"""Who a leaderboard entry is: a policy's name plus a hash of its content, whatever runs it.

The store keys rows by the *runner spec* the cell was evaluated with (``five``,
``baselines/learned/x.zip``, ``baselines/learned/x.rules``); the board groups runner specs into
one entry per :class:`PolicyIdentity`:

* ``name``: a reference policy's name, else the file's stem (short, for tables and legends);
* ``content``: 12 hex digits of SHA-256 over what defines the policy (the rule text, the
  checkpoint's bytes), never over how its path was spelled.

A rule file that ``train/ship.py`` exported from a checkpoint beside it (``x.rules`` next to
``x.zip``, its first line ``# x.zip: ...``) is the *same policy* as the checkpoint: it takes the
checkpoint's identity, with runner ``rules`` (the compiled simulator) beside the checkpoint's
``checkpoint`` (the exact executor). The board shows such a policy once and checks that its
runners gave identical rows wherever both ran (``report.build_board``).

Paths are normalised (:func:`canonical_spec`) before anything is stored, so an absolute path,
``./x.rules`` and ``x.rules`` are one runner spec.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import importlib.util
from dataclasses import dataclass
from pathlib import Path


def checkout_root() -> Path | None:
    """The source checkout this package runs from (an editable install, or ``PYTHONPATH``), or
    None for an installed wheel: nothing needs a checkout; paths inside one are stored relative
    to it, so a database is the same whoever's checkout wrote it."""
    root = Path(__file__).resolve().parents[2]
    if (root / "pyproject.toml").is_file() and (root / "ca_env" / "__init__.py").is_file():
        return root
    return None


REPO_ROOT: Path | None = checkout_root()
#: names that are policies, not files (``make_policy`` and ``resolve_policy`` know them)
NAMED_POLICIES = ("five", "eight", "twentytwo", "switch", "random", "stay")
_PACKAGED_RULES = ("five", "eight", "twentytwo")


@dataclass(frozen=True)
class PolicyIdentity:
    name: str  # short name: reference name or file stem
    content: str  # 12 hex digits of SHA-256 over the defining content
    runner: str  # how this spec runs it: rules | checkpoint | python

    @property
    def key(self) -> str:
        """``name@content``: unique per policy, stable across paths and runners."""
        return f"{self.name}@{self.content}"


def canonical_spec(spec: str) -> str:
    """The one spelling of a runner spec: names stay, files become repo-relative POSIX paths
    (absolute and resolved when outside the checkout, or when there is no checkout)."""
    if spec in NAMED_POLICIES:
        return spec
    path = Path(spec).expanduser()
    if not path.exists():
        return spec
    resolved = path.resolve()
    if REPO_ROOT is None:
        return resolved.as_posix()
    try:
        return resolved.relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return resolved.as_posix()


def _sha(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p)
    return h.hexdigest()[:12]


def _path(spec: str) -> Path:
    """A stored spec's file: relative specs are relative to the checkout (the current directory
    when there is none)."""
    path = Path(spec)
    return path if path.is_absolute() or REPO_ROOT is None else REPO_ROOT / path


def exported_from(rules_path: Path) -> Path | None:
    """The checkpoint a rule file was exported from by ``train/ship.py``, when it lies beside it."""
    zip_path = rules_path.with_suffix(".zip")
    if not zip_path.is_file():
        return None
    with rules_path.open(encoding="utf-8") as fh:
        first = fh.readline()
    return zip_path if first.startswith(f"# {zip_path.name}:") else None


def policy_identity(spec: str) -> PolicyIdentity:
    """The identity of the policy a runner spec runs (reads the files it names)."""
    spec = canonical_spec(spec)
    pkg = importlib.resources.files("ca_env.rulesets")
    if spec in _PACKAGED_RULES:
        return PolicyIdentity(spec, _sha(pkg.joinpath(f"{spec}.rules").read_bytes()), "rules")
    if spec == "switch":
        import ca_env.policies.switching as switching

        parts = [pkg.joinpath(f"{n}.rules").read_bytes() for n in ("eight", "twentytwo")]
        return PolicyIdentity(spec, _sha(*parts, Path(str(switching.__file__)).read_bytes()), "python")
    if spec in NAMED_POLICIES:  # stay, random: defined by their class
        return PolicyIdentity(spec, _sha(f"ca_env.policies.base:{spec}".encode()), "python")
    path = _path(spec)
    if not path.is_file() and _is_callable(spec):  # module:function: defined by its module's source
        module = spec.partition(":")[0]
        found = importlib.util.find_spec(module.split(".")[0]) and importlib.util.find_spec(module)
        if found is None or not found.origin or not Path(found.origin).is_file():
            raise FileNotFoundError(f"policy {spec!r}: no module {module!r}")
        return PolicyIdentity(
            spec.rpartition(":")[2], _sha(spec.encode(), Path(found.origin).read_bytes()), "python"
        )
    if not path.is_file():
        raise FileNotFoundError(f"policy {spec!r}: no such file")
    if path.suffix == ".rules":
        source = exported_from(path)
        if source is not None:
            return PolicyIdentity(source.stem, _sha(source.read_bytes()), "rules")
        return PolicyIdentity(path.stem, _sha(path.read_bytes()), "rules")
    return PolicyIdentity(path.stem, _sha(path.read_bytes()), "checkpoint")


def _is_callable(spec: str) -> bool:
    from ca_env.policies.callable import is_callable_spec

    return is_callable_spec(spec)


def identity_or_fallback(spec: str, digest: str) -> PolicyIdentity:
    """The identity, or for a file that is gone its stem and the stored digest (still one entry)."""
    try:
        return policy_identity(spec)
    except (OSError, ImportError):
        return PolicyIdentity(Path(spec).stem or spec, digest[:12], "missing")
