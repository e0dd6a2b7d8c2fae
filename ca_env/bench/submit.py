"""``ca-env bench submit`` and ``ca-env bench merge``: a policy on the board in one command, and
results computed elsewhere merged into one database.

``submit POLICY`` copies the committed board's database (``leaderboard/results.sqlite`` of the
checkout, else the copy installed with the package, else ``--board PATH``) into ``--out DIR``,
evaluates the policy there on the suite (the cells it lacks; a budget with ``--tasks`` and
``--seeds``), and prints its rank, score and 95% interval among the reference policies, then
writes the leaderboard files into DIR. The score and ranking are the board's own
(:func:`ca_env.bench.report.build_board`), so a submission is ranked as ``make leaderboard`` ranks.

A policy is anything :func:`ca_env.policies.make_policy` loads (a reference name, a rule file,
a checkpoint of ``train/``: SB3 zip with its ``ca_env.json``, ``.pt``, an RLlib directory), and
three things it does not load as they are, which :func:`prepare_policy` turns into one it does
(written under ``DIR/policies/``; the original is only read, never unpickled):

* a plain SB3 ``model.save()`` zip: its observation range and module states are read from the
  zip's text description of the observation space (``--obs-range``/``--num-states`` override),
  the shield and sampling come from flags; written beside a copy as the ``<name>.json`` that
  :func:`ca_env.policies.checkpoint.read_checkpoint_config` reads;
* a torch ``state_dict`` (what a cleanrl-style script saves, ``torch.save(agent.state_dict())``)
  with a small JSON describing the network (``--network``, default ``<name>.json`` beside it):
  ``{"prefix": "actor.", "activation": "tanh", "env_kwargs": {"obs_range": 1, "num_states": 1},
  "shield": "local", "deterministic": true}``; re-saved in ``train/torch_ppo.py``'s format;
* a Python callable ``module:function`` (``ca_env.policies.callable``): run as it is.

``merge DB...`` adds the rows of other databases to ``--db``. A row's identity is the hash of its
content (every column but when, where and how fast it ran): a row already present is skipped; a
row whose (policy, suite, task, seed) is present with other content is a conflict, and the merge
is refused, naming each conflicting row, before anything is written.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib.util
import json
import math
import os
import shutil
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: where the committed board lives in a checkout, and inside the installed package
BOARD_IN_CHECKOUT = Path("leaderboard", "results.sqlite")
BOARD_IN_PACKAGE = Path("board", "results.sqlite")
#: the JSON that describes a torch state_dict's network (``--network``)
NETWORK_KEYS = {"prefix", "activation", "env_kwargs", "shield", "deterministic", "stay_margin", "format"}
#: columns that say when, where and how fast a row ran, not what it measured
_CIRCUMSTANCES = {"date", "wall_s", "hardware", "git_commit"}


class SubmitError(ValueError):
    """A submission or merge that cannot go ahead: one line, exit status 2."""


def committed_board() -> Path | None:
    """The committed leaderboard's database: the checkout's when the package runs from one, else
    the copy installed with the package (package data ``ca_env/board/results.sqlite``)."""
    from ca_env.bench.identity import REPO_ROOT

    if REPO_ROOT is not None and (REPO_ROOT / BOARD_IN_CHECKOUT).is_file():
        return REPO_ROOT / BOARD_IN_CHECKOUT
    packaged = Path(__file__).resolve().parents[1] / BOARD_IN_PACKAGE  # ca_env/board/
    return packaged if packaged.is_file() else None


# ------------------------------------------------------------------------ policies
@dataclass(frozen=True)
class PolicyOptions:
    """Settings of a plain SB3 zip (flags); None: read from the zip or the default."""

    obs_range: int | None = None
    num_states: int | None = None
    shield: str | None = None
    deterministic: bool | None = None
    stay_margin: float | None = None
    network: Path | None = None  # the JSON describing a torch state_dict

    def given(self) -> bool:
        return any(v is not None for v in (self.obs_range, self.num_states, self.shield, self.stay_margin))


def observation_layout(zip_path: Path) -> tuple[int, int]:
    """(obs_range, num_states) of a plain SB3 zip, from the text description SB3 writes of the
    observation space (its shape: the flat one-hot window, ``num_channels(states) * (2r+1)^2``)."""
    from ca_env.core.limits import read_capped
    from ca_env.core.observe import num_channels
    from ca_env.policies.checkpoint import MAX_JSON_BYTES

    try:
        with zipfile.ZipFile(zip_path) as archive, archive.open("data") as member:
            data = json.loads(read_capped(member, MAX_JSON_BYTES, f"{zip_path}: member 'data'"))
    except (KeyError, ValueError, zipfile.BadZipFile) as err:
        raise SubmitError(f"{zip_path}: no readable member 'data' ({err})") from None
    if not isinstance(data, dict):
        raise SubmitError(f"{zip_path}: member 'data' is not a JSON object")
    space = data.get("observation_space")
    shape_text = space.get("_shape") if isinstance(space, dict) else None
    try:
        shape = ast.literal_eval(str(shape_text))
        size = int(math.prod(int(s) for s in shape))
    except (ValueError, SyntaxError, TypeError):
        raise SubmitError(
            f"{zip_path}: the zip does not describe its observation shape; pass --obs-range (and --num-states)"
        ) from None
    fits = [(r, s) for s in range(1, 65) for r in range(1, 33) if num_channels(s) * (2 * r + 1) ** 2 == size]
    if len(fits) != 1:
        raise SubmitError(
            f"{zip_path}: an observation of {size} values fits {len(fits)} (obs_range, num_states) "
            "pairs; pass --obs-range and --num-states"
        )
    return fits[0]


def _plain_sb3(path: Path, out: Path, options: PolicyOptions) -> str:
    """A copy of a plain SB3 zip under ``out/policies`` with its settings beside it."""
    radius, states = options.obs_range, options.num_states
    if radius is None or states is None:
        found_r, found_s = observation_layout(path)
        radius = found_r if radius is None else radius
        states = found_s if states is None else states
    meta: dict[str, Any] = {
        "env_kwargs": {"obs_range": radius, "num_states": states},
        "shield": options.shield or "none",
        "deterministic": True if options.deterministic is None else options.deterministic,
    }
    if options.stay_margin is not None:
        meta["stay_margin"] = options.stay_margin
    dest = out / "policies" / path.name
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.resolve() != path.resolve():
        shutil.copyfile(path, dest)
    dest.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    from ca_env.policies.checkpoint import read_checkpoint_config

    read_checkpoint_config(dest)  # the settings as the loader will read them
    return str(dest)


def _state_dict(path: Path, out: Path, options: PolicyOptions) -> str:
    """A torch state_dict plus its network JSON, re-saved in train/torch_ppo.py's format."""
    import torch

    from ca_env.policies.checkpoint import MAX_WEIGHTS_BYTES, check_policy_meta
    from ca_env.policies.torch_native import TORCH_ALGO, TORCH_FORMAT, read_torch_checkpoint

    desc_path = options.network or path.with_suffix(".json")
    if not desc_path.is_file():
        raise SubmitError(
            f"{path}: a torch state_dict needs a JSON describing its network (--network, or "
            f'{path.with_suffix(".json").name} beside it), e.g. {{"prefix": "actor.", "activation": "tanh", '
            '"env_kwargs": {"obs_range": 1}}'
        )
    if desc_path.stat().st_size > 1024**2:
        raise SubmitError(f"{desc_path}: larger than 1 MiB")
    try:
        desc = json.loads(desc_path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as err:
        raise SubmitError(f"{desc_path}: not JSON ({err})") from None
    if not isinstance(desc, dict):
        raise SubmitError(f"{desc_path}: must be a JSON object")
    unknown = sorted(set(desc) - NETWORK_KEYS)
    if unknown:
        raise SubmitError(f"{desc_path}: unknown keys {unknown} (known: {sorted(NETWORK_KEYS)})")
    if desc.get("activation", "tanh") != "tanh":
        raise SubmitError(
            f"{desc_path}: activation {desc.get('activation')!r}: a state_dict network must be "
            "Linear layers with Tanh between them (as cleanrl's and train/torch_ppo.py's actors)"
        )
    prefix = desc.get("prefix", "")
    if not isinstance(prefix, str):
        raise SubmitError(f"{desc_path}: prefix must be a string")
    if path.stat().st_size > MAX_WEIGHTS_BYTES:
        raise SubmitError(f"{path}: larger than {MAX_WEIGHTS_BYTES} bytes")
    try:
        import io

        state = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad or hostile file
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise SubmitError(f"{path}: not a torch state_dict ({first[:300]})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise SubmitError(f"{path}: a state_dict is a dict of tensors")
    actor = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    if not actor:
        raise SubmitError(f"{path}: no tensor starts with the prefix {prefix!r} of {desc_path.name}")
    meta = {k: desc[k] for k in ("env_kwargs", "shield", "deterministic", "stay_margin") if k in desc}
    for flag, key in ((options.shield, "shield"), (options.deterministic, "deterministic")):
        if flag is not None:
            meta[key] = flag
    meta.setdefault("env_kwargs", {})
    if options.obs_range is not None:
        meta["env_kwargs"]["obs_range"] = options.obs_range
    if options.num_states is not None:
        meta["env_kwargs"]["num_states"] = options.num_states
    meta = {"algo": TORCH_ALGO, "source": path.name, **meta}
    check_policy_meta(meta, desc_path)
    dest = out / "policies" / f"{path.stem}.pt"
    dest.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(meta, indent=2, sort_keys=True)
    torch.save({"format": TORCH_FORMAT, "meta": text, "actor": actor}, dest)
    read_torch_checkpoint(dest)  # the layers chain and fit the observation: checked now
    return str(dest)


def prepare_policy(policy: str, out: Path, options: PolicyOptions | None = None) -> str:
    """The runner spec of ``policy``: as given when :func:`ca_env.policies.make_policy` loads it,
    else the path of the converted file written under ``out/policies`` (see the module doc)."""
    from ca_env.bench.identity import NAMED_POLICIES
    from ca_env.policies.callable import is_callable_spec
    from ca_env.policies.checkpoint import CONFIG_MEMBER

    options = options or PolicyOptions()
    path = Path(policy).expanduser()
    if policy in NAMED_POLICIES or (is_callable_spec(policy) and not path.exists()):
        return policy
    if not path.exists():
        raise SubmitError(f"policy {policy!r}: no such file, and not a policy name or module:function")
    if path.suffix == ".zip" and zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            has_meta = CONFIG_MEMBER in archive.namelist()
        if not has_meta and not path.with_suffix(".json").is_file() or options.given():
            if has_meta:
                raise SubmitError(
                    f"{path}: the checkpoint records its own settings ({CONFIG_MEMBER}); drop the flags"
                )
            return _plain_sb3(path, out, options)
        return policy
    if path.suffix in (".pt", ".pth") and path.is_file():
        if _is_torch_native(path) and options.network is None:
            return policy
        return _state_dict(path, out, options)
    return policy


def _is_torch_native(path: Path) -> bool:
    """Whether ``path`` is a checkpoint of train/torch_ppo.py (a dict with its format key)."""
    from ca_env.policies.checkpoint import CheckpointError
    from ca_env.policies.torch_native import read_torch_checkpoint

    try:
        read_torch_checkpoint(path)
    except CheckpointError as err:
        if "expected a dict with format" in str(err):
            return False
        raise SubmitError(str(err)) from None
    return True


# ------------------------------------------------------------------------ submit
@dataclass(frozen=True)
class Placement:
    """Where a submitted policy landed on the board."""

    policy: str  # the name on the board
    key: str  # name@content
    rank: int  # 1-based
    of: int  # policies on the board
    score: float
    ci95: tuple[float, float]
    runs: int
    complete: bool

    def line(self, suite: str) -> str:
        budget = "" if self.complete else " (a budget: not every seed of every task)"

        def fmt(x: float | None) -> str:
            return "-" if x is None or x != x else f"{x:.1f}"  # None or NaN: no run the score counts

        return (
            f"{self.policy} ({self.key}) on suite {suite}: rank {self.rank} of {self.of}, score "
            f"{fmt(self.score)}, 95% interval [{fmt(self.ci95[0])}, {fmt(self.ci95[1])}], {self.runs} runs{budget}"
        )


def board_suites(db: Path) -> list[str]:
    """The suite versions a results database holds rows of."""
    from ca_env.bench.store import ResultStore

    with ResultStore(db, readonly=True) as store:
        return store.suites()


def seed_database(out: Path, board: Path | None) -> Path:
    """``out/results.sqlite``: a copy of ``board`` (default: the committed board) unless it exists
    already (a resumed submission keeps what it has)."""
    db = out / "results.sqlite"
    if db.exists():
        return db
    source = board if board is not None else committed_board()
    if source is None:
        raise SubmitError(
            "no committed board found (neither leaderboard/ of a checkout nor the package's copy): pass --board PATH"
        )
    if not source.is_file():
        raise SubmitError(f"--board {source}: no such file")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, db)
    return db


def submit(
    policy: str,
    suite_version: str,
    out: Path,
    board: Path | None = None,
    tasks: list[str] | None = None,
    seeds: list[int] | None = None,
    workers: int = 1,
    options: PolicyOptions | None = None,
    progress: bool = True,
    gifs: bool = False,
) -> tuple[Placement, Any]:
    """Evaluate ``policy`` into a copy of the board under ``out`` and write the leaderboard there;
    returns its placement and the board."""
    from ca_env.bench.identity import policy_identity
    from ca_env.bench.report import build_board, write_report
    from ca_env.bench.runner import run_suite
    from ca_env.bench.store import ResultStore
    from ca_env.bench.suite import get_suite

    suite = get_suite(suite_version)
    out.mkdir(parents=True, exist_ok=True)
    db = seed_database(out, board)
    spec = prepare_policy(policy, out, options)
    held = board_suites(db)
    if suite.version not in held:
        print(
            f"ca-env: warning: the board holds no results of suite {suite.version} (it holds "
            f"{', '.join(held) or 'none'}): the policy is ranked against nothing of it; --suite "
            f"{held[-1] if held else '...'} ranks it against the reference policies",
            file=sys.stderr,
        )
    with ResultStore(db) as store:
        run_suite(suite, store, [spec], tasks, workers=workers, progress=progress, seeds=seeds)
        rows = store.rows(suite.version)
    result = build_board(suite, rows)
    key = policy_identity(spec).key
    ranked = [p.key for p in result.policies]
    if key not in ranked:
        raise SubmitError(f"policy {policy!r} ({key}) has no rows on suite {suite.version} after its run")
    i = ranked.index(key)
    p = result.policies[i]
    place = Placement(p.policy, p.key, i + 1, len(ranked), p.score, p.ci95, p.runs, p.complete)
    plots = importlib.util.find_spec("matplotlib") is not None
    if not plots:
        print(
            "ca-env: note: no plots (they need the bench extra: pip install 'ca-env[bench]')", file=sys.stderr
        )
    command = f"ca-env bench submit {policy} --suite {suite.version} --out {out}"
    write_report(result, out, command, gifs=gifs, plots=plots, trusted={spec}, workers=workers)
    return place, result


# ------------------------------------------------------------------------ merge
def row_content_hash(row: dict[str, Any]) -> str:
    """The identity of a result: SHA-256 over every column but when, where and how fast it ran."""
    from ca_env.bench.store import COLUMNS

    body = {c: row[c] for c in COLUMNS if c not in _CIRCUMSTANCES}
    return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()[:16]


def merge(target: Path, sources: list[Path]) -> dict[str, int]:
    """Add the rows of ``sources`` to ``target`` (created when missing); refuse, naming them, rows
    that conflict with the target's or with each other's, and a suite whose task hash differs.
    Returns counts: ``added``, ``present`` (identical rows already there)."""
    from ca_env.bench.store import DatabaseError, ResultStore

    incoming: dict[tuple[str, str, str, int], tuple[dict[str, Any], Path]] = {}
    conflicts: list[str] = []
    for src in sources:
        if src.resolve() == target.resolve():
            raise SubmitError(f"{src}: is the target database itself")
        try:
            with ResultStore(src, readonly=True) as store:
                rows = store.rows()
        except DatabaseError as exc:
            raise SubmitError(str(exc)) from None
        for row in rows:
            key = (row["policy"], row["suite"], row["task"], int(row["seed"]))
            seen = incoming.get(key)
            if seen is not None and row_content_hash(seen[0]) != row_content_hash(row):
                conflicts.append(_conflict(key, f"{seen[1]} and {src} differ"))
                continue
            incoming.setdefault(key, (row, src))
    try:
        store = ResultStore(target)
    except DatabaseError as exc:
        raise SubmitError(str(exc)) from None
    with store:
        have = {(r["policy"], r["suite"], r["task"], int(r["seed"])): r for r in store.rows()}
        hashes = {}
        for (policy, suite, task, seed), (row, src) in incoming.items():
            hashes.setdefault(suite, set()).add(row["suite_hash"])
            old = have.get((policy, suite, task, seed))
            if old is not None and row_content_hash(old) != row_content_hash(row):
                why = (
                    "another version of the policy"
                    if old["policy_digest"] != row["policy_digest"]
                    else "other results"
                )
                conflicts.append(_conflict((policy, suite, task, seed), f"{src} holds {why} than {target}"))
        for suite, found in sorted(hashes.items()):
            theirs = {r["suite_hash"] for r in have.values() if r["suite"] == suite}
            if len(found | theirs) > 1:
                raise SubmitError(
                    f"suite {suite}: the databases hold task hashes {', '.join(sorted(found | theirs))}: "
                    "a task changed without a new suite version; nothing merged"
                )
        if conflicts:
            shown = "; ".join(conflicts[:5]) + (
                f"; and {len(conflicts) - 5} more" if len(conflicts) > 5 else ""
            )
            raise SubmitError(f"{len(conflicts)} conflicting rows, nothing merged: {shown}")
        added = 0
        for key, (row, _) in incoming.items():
            if key in have:
                continue
            store.write({**row, "task_kwargs": json.dumps(row["task_kwargs"], sort_keys=True)})
            added += 1
    return {"added": added, "present": len(incoming) - added}


def _conflict(key: tuple[str, str, str, int], why: str) -> str:
    policy, suite, task, seed = key
    return f"{policy} {suite}/{task} seed {seed} ({why})"


# ------------------------------------------------------------------------ command line
def add_parsers(bsub: argparse._SubParsersAction, default_suite: str, default_db: str) -> None:
    """``bench submit`` and ``bench merge`` (wired in by :mod:`ca_env.bench.cli`)."""
    s = bsub.add_parser(
        "submit",
        help="evaluate a policy into a copy of the committed board and print its rank, score and interval",
        description="Evaluate POLICY on the suite into a copy of the committed board (DIR/results.sqlite) "
        "and print its rank, score and 95%% interval among the reference policies; the leaderboard "
        "files go to DIR.",
    )
    s.add_argument(
        "policy",
        metavar="POLICY",
        help="a name, a .rules file, a checkpoint (.zip with or without ca_env.json, .pt, RLlib dir), "
        "a torch state_dict (.pt/.pth with --network JSON) or module:function",
    )
    s.add_argument("--suite", default=default_suite, help=f"suite version (default {default_suite})")
    s.add_argument(
        "--out", default="out/submission", metavar="DIR", help="where the board goes (default out/submission)"
    )
    s.add_argument(
        "--board",
        type=Path,
        default=None,
        metavar="DB",
        help="seed from this database instead of the committed board",
    )
    s.add_argument(
        "--tasks", nargs="+", metavar="TASK", help="only these tasks (a budget: the board marks it)"
    )
    s.add_argument(
        "--seeds", nargs="+", type=int, metavar="SEED", help="only these seeds of each task (a budget)"
    )
    s.add_argument("--workers", type=int, default=None, help="parallel processes (default: CPU count)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--gifs", action="store_true", help="also write the per-task GIFs (re-runs the policies)")
    g = s.add_argument_group(
        "settings of a plain SB3 zip or a state_dict (read from the file when not given)"
    )
    g.add_argument(
        "--obs-range", type=int, default=None, help="the observation range r the network saw ((2r+1)^2 cells)"
    )
    g.add_argument("--num-states", type=int, default=None, help="module states of the policy")
    g.add_argument(
        "--shield", choices=("none", "local"), default=None, help="the action shield it was trained with"
    )
    g.add_argument(
        "--sample",
        action="store_true",
        help="sample from the network's distribution (default: its most likely move)",
    )
    g.add_argument("--stay-margin", type=float, default=None, help="logit margin a move needs over staying")
    g.add_argument(
        "--network",
        type=Path,
        default=None,
        metavar="JSON",
        help="the JSON describing a state_dict's network",
    )
    s.set_defaults(handler=cmd_submit)

    m = bsub.add_parser(
        "merge",
        help="merge the results of other databases into one (conflicting rows refused)",
        description="Add the rows of DB... to --db. Rows already there are skipped; a row whose policy, "
        "suite, task and seed are there with other results is a conflict: nothing is merged.",
    )
    m.add_argument("sources", nargs="+", type=Path, metavar="DB", help="databases to merge from")
    m.add_argument(
        "--db", type=Path, default=Path(default_db), help=f"the database merged into (default {default_db})"
    )
    m.set_defaults(handler=cmd_merge)


def cmd_submit(args: argparse.Namespace) -> int:
    from ca_env.bench.report import format_table
    from ca_env.bench.store import DatabaseError

    options = PolicyOptions(
        obs_range=args.obs_range,
        num_states=args.num_states,
        shield=args.shield,
        deterministic=False if args.sample else None,
        stay_margin=args.stay_margin,
        network=args.network,
    )
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise SubmitError(f"--workers must be >= 1, got {workers}")
    out = Path(args.out)
    try:
        place, board = submit(
            args.policy, args.suite, out, args.board, args.tasks, args.seeds, workers, options,
            progress=not args.no_progress, gifs=args.gifs,
        )  # fmt: skip
    except KeyError as exc:  # an unknown suite or task
        raise SubmitError(exc.args[0]) from None
    except DatabaseError as exc:
        raise SubmitError(str(exc)) from None
    print(format_table(board))
    print()
    print(place.line(board.suite.version))
    print(f"board written to {out}/ (results in {out / 'results.sqlite'})")
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    counts = merge(args.db, args.sources)
    print(
        f"merged {len(args.sources)} databases into {args.db}: {counts['added']} rows added, {counts['present']} already there"
    )
    return 0
