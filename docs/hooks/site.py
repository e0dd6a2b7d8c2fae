"""mkdocs hooks: the parts of the site that must come from the code, made at build time.

Registered in ``mkdocs.yml`` (``hooks:``). Nothing they make is committed, so no page can drift
from the code it describes:

* one page per registered env id (``envs/<Name>-vN.md``): the registry's kwargs, the spaces of
  a freshly made env, the sections of the ParallelEnv docstring, and a GIF filmed at build time;
* one page per script in ``tutorials/`` (its docstring, then its code);
* the pictures of the legal moves on the model page, each move checked by the core's kernel;
* on the rule-language page, the loader's own message for every error, made by loading an
  example (``RULE_ERRORS``; ``tests/test_docs.py`` fails when a ``raise`` in the loader has none);
* on the benchmark page, the scoring docstring and ``leaderboard/LEADERBOARD.md`` with the files
  it links, as they are at build time;
* on the verifier page, a verification run and its counterexample.

A page asks for a generated part with a marker line ``<!-- ca_env:NAME -->``. Pictures are
cached under ``build/docs-cache/``, keyed by a hash of the package sources.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import io
import os
import re
import textwrap
from collections.abc import Callable
from pathlib import Path

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / "build" / "docs-cache"
LEADERBOARD = ROOT / "leaderboard"
TUTORIALS = ROOT / "tutorials"
MARKER = re.compile(r"^<!-- ca_env:(?P<name>\S+) -->$", re.M)

os.environ.setdefault("OMP_WAIT_POLICY", "passive")

#: tutorials in teaching order, with their nav titles; a script not listed here comes last
TUTORIAL_ORDER = {
    "write_a_rule_set": "Write, verify and film a rule set",
    "maskable_ppo_to_leaderboard": "MaskablePPO onto the leaderboard",
    "cleanrl_parallel_env": "The ParallelEnv, cleanrl-style",
    "rllib_parallel_env": "The ParallelEnv from RLlib",
    "evaluate_on_ray": "Evaluate on Ray",
}

#: env name -> (policy filmed on its page, rounds filmed, rounds per frame)
FILMS = {"Locomotion": ("five", 240, 2), "Obstacles": ("eight", 420, 3), "Layers": ("eight", 240, 2)}


#: (what is wrong, a rule file that has exactly that mistake); the page shows the loader's message.
#: None stands for a file that does not exist, bytes for a file of those bytes.
def _too_large(path: Path) -> contextlib.AbstractContextManager:
    """A sparse file one byte over the loader's size limit (nothing is written to disk)."""
    from ca_env.rulelang.language import MAX_RULE_FILE_BYTES

    with path.open("wb") as fh:
        fh.truncate(MAX_RULE_FILE_BYTES + 1)
    return contextlib.nullcontext()


def _unreadable(path: Path) -> contextlib.AbstractContextManager:
    """A file the system refuses to read (simulated: the docs build runs as any user, root too)."""
    from unittest import mock

    path.write_text("name: x\n", encoding="utf-8")
    return mock.patch.object(Path, "read_bytes", side_effect=PermissionError(13, "Permission denied"))


RULE_ERRORS: list[tuple[str, str | bytes | Callable[[Path], contextlib.AbstractContextManager] | None]] = [
    ("no such file (and not a built-in name)", None),
    ("a file larger than the loader reads (64 MiB)", _too_large),
    ("a file that cannot be read", _unreadable),
    ("a file that is not UTF-8 text", b"name: caf\xe9\n"),
    ("a pattern row before any rule header", "name: x\n    ? @ ?\n"),
    ("a line starting with `rule` that is not `rule NAME: ACTIONS`", "rule R1 move N\n"),
    ("an unknown header key or a stray line", "speed: fast\n"),
    ("a header key after the first rule", "rule R1: move E\n    # @ .\n    # # #\nname: late\n"),
    ("`exclusive:` other than yes or no", "exclusive: maybe\nrule R1: move E\n    # @ .\n    # # #\n"),
    ("no rule at all", "name: empty\n"),
    ("`initial:` without `states:`", "initial: active\nrule R1: move E\n    # @ .\n    # # #\n"),
    ("a state not written name=LETTER", "states: inactive active\nrule R1: move E\n    # @ .\n    # # #\n"),
    (
        "a state letter that is a symbol",
        "states: inactive=I active=X\nrule R1: move E\n    # @ .\n    # # #\n",
    ),
    ("fewer than two states, or repeated ones", "states: a=A a=B\nrule R1: move E\n    # @ .\n    # # #\n"),
    (
        "an unknown `initial:` state",
        "states: inactive=I active=A\ninitial: asleep\nrule R1: move E\n    # @ .\n    # # #\n",
    ),
    ("a rule with no action", "rule R1:\n    # @ .\n    # # #\n"),
    ("an unknown action", "rule R1: jump E\n    # @ .\n    # # #\n"),
    ("an unknown direction", "rule R1: move EAST\n    # @ .\n    # # #\n"),
    ("`set` or `when` without `states:`", "rule R1: set active\n    # @ .\n    # # #\n"),
    (
        "`set` or `when` of an undeclared state",
        "states: inactive=I active=A\nrule R1: set asleep\n    # @ .\n    # # #\n",
    ),
    (
        "`when` alone: neither a move nor a state change",
        "states: inactive=I active=A\nrule R1: when active\n    A @ .\n",
    ),
    ("a symbol of two characters", "rule R1: move E\n    ## @ .\n"),
    ("an unknown symbol", "rule R1: move E\n    # @ *\n"),
    ("ragged pattern rows", "rule R1: move E\n    # @ .\n    # #\n"),
    ("a rule with no pattern", "rule R1: move E\n"),
    ("no `@` in the pattern", "rule R1: move E\n    # # .\n"),
    ("two `@` in the pattern", "rule R1: move E\n    @ @ .\n    # # #\n"),
    (
        "two rules with one name",
        "rule R1: move E\n    # @ .\n    # # #\nrule R1: move E\n    # @ .\n    # # #\n",
    ),
    ("a move whose destination is not tested empty", "rule R1: move E\n    # @ ?\n    # # #\n"),
    ("a slide with nothing to slide along", "rule R1: move E\n    ? ? ?\n    # @ .\n    ? ? ?\n"),
    (
        "a corner turn without a free way past the corner",
        "rule R1: move NE\n    ? ? .\n    # @ #\n    # # #\n",
    ),
    ("a corner turn without a pivot module", "rule R1: move NE\n    ? . .\n    ? @ ?\n    ? ? ?\n"),
    (
        "patterns that span more than 64 cells together (the window is one 64-bit board)",
        "rule R1: move E\n"
        + "    . . . . . . . . .\n" * 4
        + "    . . . . @ . . . .\n"
        + "    # # # # # # # # #\n"
        + "    . . . . . . . . .\n" * 3,
    ),
    (
        "two rules of an exclusive set that can match one neighbourhood",
        "exclusive: yes\nrule R1: move E\n    # @ .\n    # # #\nrule R2: move E\n    ? @ .\n    # # #\n",
    ),
]

#: the legal-move pictures: (file, caption, mover (x, y), direction, other modules, terrain)
MOVES = [
    ("slide", "Slide east along the modules below", (1, 1), "E", [(0, 0), (1, 0), (2, 0), (0, 1)], "flat"),
    (
        "convex",
        "Convex turn round the pivot's corner",
        (1, 1),
        "NE",
        [(0, 0), (1, 0), (2, 0), (2, 1)],
        "flat",
    ),
    (
        "concave",
        "Concave transition: up the new face",
        (1, 1),
        "N",
        [(0, 0), (1, 0), (2, 0), (2, 1), (2, 2)],
        "flat",
    ),
]
#: moves the physics refuses, in the same layout
ILLEGAL = [
    ("no-surface", "Refused: nothing to slide along", (1, 1), "E", [(0, 0), (0, 1), (1, 0)], "flat"),
    (
        "no-way-past",
        "Refused: the way past the corner is blocked",
        (1, 1),
        "NE",
        [(0, 0), (1, 0), (2, 0), (2, 1), (1, 2), (0, 1)],
        "flat",
    ),
    (
        "obstacle",
        "Refused: the target is an obstacle",
        (1, 1),
        "E",
        [(0, 0), (1, 0), (0, 1)],
        "wall:x=2,h=2,w=1",
    ),
]


# ------------------------------------------------------------------------------------ helpers
def _source_key() -> str:
    """Hash of the package, rules, leaderboard and hook sources: the cache's version."""
    h = hashlib.sha256()
    for base in (ROOT / "ca_env", ROOT / "rules", Path(__file__).parent):
        for p in sorted(base.rglob("*")):
            if p.suffix in (".py", ".rules", ".map") and "__pycache__" not in p.parts:
                h.update(p.relative_to(ROOT).as_posix().encode())
                h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _cached(name: str, make) -> bytes:
    """Bytes of a generated picture, made once per source version."""
    path = CACHE / _KEY / name
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        data = make()
        # a name of this process's own: builds in parallel (test workers) share the cache
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
    return path.read_bytes()


def _png(img) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _gif(frames, fps: int = 10) -> bytes:
    from ca_env.core.render import save_gif

    path = CACHE / _KEY / f"tmp-film-{os.getpid()}.gif"  # per process: parallel builds share CACHE
    path.parent.mkdir(parents=True, exist_ok=True)
    save_gif(frames, path, fps=fps)
    data = path.read_bytes()
    path.unlink()
    return data


def _specs():
    from ca_env.envs.registration import registry

    return [registry[k] for k in sorted(registry, key=lambda i: (i.split("-v")[0], int(i.rsplit("v", 1)[1])))]


def _tutorial_scripts() -> list[Path]:
    order = list(TUTORIAL_ORDER)
    return sorted(
        TUTORIALS.glob("*.py"), key=lambda p: (order.index(p.stem) if p.stem in order else len(order), p.stem)
    )


def _page_name(env_id: str) -> str:
    return env_id.split("/", 1)[1]


_KEY = ""


# --------------------------------------------------------------------------------- mkdocs hooks
def on_config(config):
    """Fill the nav's Environments and Tutorials sections from the registry and tutorials/."""
    global _KEY
    _KEY = _source_key()
    envs = ["envs/index.md", *[f"envs/{_page_name(s.id)}.md" for s in _specs()]]
    tutorials: list = ["tutorials/index.md"]
    for p in _tutorial_scripts():
        page = f"tutorials/{p.stem}.md"
        tutorials.append({TUTORIAL_ORDER[p.stem]: page} if p.stem in TUTORIAL_ORDER else page)
    for item in config["nav"]:
        if isinstance(item, dict) and "Environments" in item:
            item["Environments"] = envs
        if isinstance(item, dict) and "Tutorials" in item:
            item["Tutorials"] = tutorials
        if isinstance(item, dict) and "The model" in item and (ROOT / "docs" / "model.md").is_file():
            item["The model"] = ["model/index.md", "model.md"]
    return config


def on_files(files: Files, config) -> Files:
    """Add the generated pages and pictures."""

    def add(uri: str, content: str | bytes) -> None:
        files.append(File.generated(config, uri, content=content))

    env_rows = []
    for spec in _specs():
        name = _page_name(spec.id)
        add(f"envs/{name}.md", env_page(spec))
        add(f"envs/gifs/{name}.gif", _cached(f"env-{name}.gif", lambda s=spec: film(s)))
        env_rows.append(f"| [`{spec.id}`]({name}.md) | {spec.description} | {_kwargs_md(spec.kwargs)} |")
    add("envs/index.md", ENVS_INDEX.format(rows="\n".join(env_rows)))
    rows = []
    for path in _tutorial_scripts():
        title, page = tutorial_page(path)
        add(f"tutorials/{path.stem}.md", page)
        rows.append(f"| [{title}]({path.stem}.md) | `tutorials/{path.name}` |")
    add("tutorials/index.md", TUTORIALS_INDEX.format(rows="\n".join(rows)))
    for fname, *_ in MOVES + ILLEGAL:
        add(f"model/moves/{fname}.png", _cached(f"move-{fname}.png", lambda f=fname: move_picture(f)))
    for rel in leaderboard_links():
        add(f"benchmark/{rel}", (LEADERBOARD / rel).read_bytes())
    return files


#: a Sphinx role as mkdocstrings renders it (Google-style docstrings keep roles as text)
SPHINX_ROLE = re.compile(r":(?:class|func|meth|mod|data|attr|exc|obj):<code>~?([^<]*)</code>")


def _role_name(match: re.Match) -> str:
    name = match[1]
    return f"<code>{name.rsplit('.', 1)[-1] if match[0].count('~') else name}</code>"


def on_page_content(html: str, page, config, files) -> str:
    """The docstrings' Sphinx roles (``:class:`X```) as plain code in the API pages, not as raw
    role text (``tests/test_docs.py::test_api_pages_show_no_raw_roles``)."""
    return SPHINX_ROLE.sub(_role_name, html)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Replace each ``<!-- ca_env:NAME -->`` marker line with its generated part."""

    def part(match: re.Match) -> str:
        name = match["name"]
        kind, _, arg = name.partition(":")
        if kind not in PARTS:
            raise ValueError(
                f"{page.file.src_uri}: unknown generated part {name!r} (known: {', '.join(PARTS)})"
            )
        return PARTS[kind](arg)

    return MARKER.sub(part, markdown)


# ------------------------------------------------------------------------------------ env pages
ENVS_INDEX = """# Environments

Every id is a variant of one env, `LatticeParallelEnv` (a PettingZoo `ParallelEnv`, every module
an agent), with a few kwargs fixed; any kwarg can still be overridden:
`ca_env.make(id, **kwargs)` (ParallelEnv), `ca_env.make_aec(id)` (one module a turn) and
`ca_env.make_vec(id, num_worlds)` (the batched stable-baselines3 `VecEnv`), or
`pettingzoo.make("parallel", id)`. A `-v1` id differs from its `-v0` in one default, the
schedule (`"turns"`: the paper's semantics, the benchmark's protocol).

| id | what it is | registered kwargs |
|---|---|---|
{rows}

The GIF on each page is made when the site is built, from the code of this checkout.
"""


def _kwargs_md(kwargs: dict) -> str:
    return ", ".join(f"`{k}={v!r}`" for k, v in kwargs.items()) or "none"


def _docstring_sections() -> dict[str, str]:
    """The ``## Section`` blocks of the ParallelEnv docstring, as Markdown."""
    from ca_env.envs.parallel import LatticeParallelEnv

    doc = inspect.cleandoc(LatticeParallelEnv.__doc__ or "")
    sections: dict[str, str] = {}
    for block in re.split(r"^## ", doc, flags=re.M)[1:]:
        title, _, body = block.partition("\n")
        sections[title.strip()] = _rst_to_md(textwrap.dedent(body).strip())
    return sections


def _rst_to_md(text: str) -> str:
    """The docstrings' few reStructuredText habits as Markdown (roles become code)."""
    text = re.sub(r":(?:class|func|meth|mod|data|attr):`~?([^`]+)`", r"`\1`", text)
    lines, out, in_code = text.splitlines(), [], False
    for line in lines:  # a doctest block becomes a fenced pycon block
        is_code = line.startswith(">>>") or (in_code and line.strip() != "")
        if is_code and not in_code:
            out.append("```pycon")
        if in_code and not is_code:
            out.append("```")
        in_code = is_code
        out.append(line)
    if in_code:
        out.append("```")
    return "\n".join(out)


def env_page(spec) -> str:
    """One env id's page: Gymnasium's sections, this id's facts first."""
    import ca_env

    name = _page_name(spec.id)
    family, version = name.rsplit("-", 1)
    env = ca_env.make(spec.id)
    agent = env.possible_agents[0]
    obs_space, act_space = env.observation_space(agent), env.action_space(agent)
    cfg = env.unwrapped.config
    policy, rounds, every = FILMS.get(family, ("eight", 200, 2))
    siblings = [s for s in _specs() if _page_name(s.id).rsplit("-", 1)[0] == family and s.id != spec.id]
    env.close()
    sections = _docstring_sections()
    how = (
        "played through this env (`ca_env.make`) with the rule set as a `Policy` (`PolicyAgent`), "
        "one frame per step"
        if cfg.schedule != "turns"
        else 'run by the compiled `Simulator`, which this env\'s `schedule="turns"` reproduces move by '
        "move (`tests/test_env_options.py`); a step of this env is a batch of turns, not a round"
    )
    lines = [
        f"# {spec.id}",
        "",
        f"{spec.description}",
        "",
        f"![{spec.id}: the {policy} rule set, {rounds} rounds](gifs/{name}.gif)",
        "",
        f"*The `{policy}` rule set on this id's robot and terrain, seed 0, {rounds} rounds, a frame every "
        f"{every} rounds; {how}. Blue: modules, grey: obstacles, dark: the floor.*",
        "",
        "| | |",
        "|---|---|",
        f'| make | `ca_env.make("{spec.id}")` |',
        f"| registered kwargs | {_kwargs_md(spec.kwargs)} |",
        f"| robot, terrain | `{cfg.shape}` ({len(env.possible_agents)} agents `module_0` .. "
        f"`module_{len(env.possible_agents) - 1}`), `{cfg.terrain}` |",
        f"| schedule, shield, reward | `{cfg.schedule}`, `{cfg.shield}`, `{cfg.reward}` |",
        f"| action space | `{act_space}` |",
        f"| observation space | `{obs_space}` |",
        f"| state space | `{env.state_space}` |",
        f"| other versions | {', '.join(f'[`{s.id}`]({_page_name(s.id)}.md)' for s in siblings) or 'none'} |",
        "",
    ]
    for title in ("Description", "Action Space", "Observation Space", "Rewards", "Episode End", "Arguments"):
        if title in sections:
            lines += [f"## {title}", "", sections[title], ""]
    lines += ["## Version History", "", f"This page: **{version}**.", ""]
    lines += [sections.get("Version History", ""), ""]
    example = sections.get("Example", "").replace("ca_env/Locomotion-v0", spec.id)
    if example:
        lines += ["## Example", "", example, ""]
    lines += [
        "## See also",
        "",
        "[The model](../model/index.md) (moves, schedules), [the benchmark](../benchmark/index.md) "
        "(tasks are built from these ids), [the API of the env](../api/envs.md).",
        "",
    ]
    return "\n".join(lines)


def film(spec) -> bytes:
    """The GIF of an env page: its rule set on its robot and terrain (see :data:`FILMS`)."""
    import ca_env
    from ca_env.core.render import frame_ranges, render_rgb
    from ca_env.core.simulator import Simulator
    from ca_env.envs.agents import PolicyAgent
    from ca_env.policies import make_policy
    from ca_env.rulelang import load_rules

    family = _page_name(spec.id).rsplit("-", 1)[0]
    policy, rounds, every = FILMS.get(family, ("eight", 200, 2))
    env = ca_env.make(spec.id, max_cycles=rounds)
    cfg, terrain = env.unwrapped.config, env.unwrapped.lattice.terrain
    snaps = []
    if cfg.schedule == "turns":
        sim = Simulator(load_rules(policy), shape=cfg.shape, terrain=cfg.terrain, seed=0)
        snaps.append((sim.world.pos[0].copy(), sim.world.state[0].copy()))
        for _ in range(rounds // every):
            sim.run(every)
            snaps.append((sim.world.pos[0].copy(), sim.world.state[0].copy()))
    else:
        act = PolicyAgent(make_policy(policy), env, seed=0)
        obs, _ = env.reset(seed=0)
        world = env.unwrapped.lattice.world
        snaps.append((world.pos[0].copy(), world.state[0].copy()))
        for step in range(1, rounds + 1):
            obs, *_ = env.step(act(obs))
            if step % every == 0:
                snaps.append((world.pos[0].copy(), world.state[0].copy()))
            if not env.agents:
                break
    env.close()
    xr, yr = frame_ranges([p for p, _ in snaps], terrain)
    return _gif([render_rgb(p, s, terrain, cell_px=8, x_range=xr, y_range=yr) for p, s in snaps], fps=15)


# ----------------------------------------------------------------------------------- tutorials
TUTORIALS_INDEX = """# Tutorials

Plain scripts in `tutorials/`, each a page here. `make test` runs every one of them with a
small budget (`tests/test_docs.py`, marker `tutorial`; those on Ray skip without the `ray`
extra), so none can fall behind the code. Run one from the repository root:
`.venv/bin/python tutorials/NAME.py --help`.

| tutorial | script |
|---|---|
{rows}
"""


def tutorial_page(path: Path) -> tuple[str, str]:
    """(title, page): the script's docstring as prose, then the script without it."""
    import ast

    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text)
    doc = ast.get_docstring(tree) or f"# {path.stem}"
    body_start = tree.body[1].lineno if len(tree.body) > 1 else 1
    code = "\n".join(text.splitlines()[body_start - 1 :])
    title = doc.splitlines()[0].lstrip("# ").strip()
    page = f"{doc}\n\n## The script: `tutorials/{path.name}`\n\n```python\n{code}\n```\n"
    return title, page


# ------------------------------------------------------------------------------ move pictures
def move_picture(fname: str) -> bytes:
    """Before and after of one move (the mover orange), checked against ``kernels.is_legal``."""
    import numpy as np

    from ca_env.core import kernels as K
    from ca_env.core.geometry import DIRECTION_INDEX, DIRECTIONS, MODULE, OBSTACLE
    from ca_env.core.render import render_rgb
    from ca_env.core.terrain import parse_terrain

    entry = next(m for m in MOVES + ILLEGAL if m[0] == fname)
    _, _, mover, dname, modules, spec = entry
    terrain = parse_terrain(spec)
    d = DIRECTION_INDEX[dname]
    cells = np.zeros((1, 1, 9, 9), np.uint8)  # window cell (gx, gy) = world (x + 3, y + 3)
    for gy in range(9):
        for gx in range(9):
            if terrain.obstacles(np.array([gx - 3]), np.array([gy - 3]))[0]:
                cells[0, 0, gy, gx] = OBSTACLE
    for x, y in [*modules, mover]:
        cells[0, 0, y + 3, x + 3] = MODULE
    legal = bool(K.is_legal(cells, 0, 0, mover[0] + 3, mover[1] + 3, d))
    if legal != (entry in MOVES):
        raise AssertionError(f"move picture {fname}: the core says legal={legal}")
    dx, dy = (int(v) for v in DIRECTIONS[d])
    after = (mover[0] + dx, mover[1] + dy) if legal else mover
    state = np.array([0] * len(modules) + [1], np.uint8)
    frames = [
        render_rgb(
            np.array([*modules, m], np.int64), state, terrain, cell_px=24, x_range=(-1, 4), y_range=(-1, 4)
        )
        for m in (mover, after)
    ]
    mid = np.full((frames[0].shape[0], 24, 3), 255, np.uint8)
    h = mid.shape[0] // 2
    colour = (0, 0, 0) if legal else (200, 0, 0)  # an arrow, red if refused
    mid[h - 1 : h + 2, 2:20] = colour
    for k in range(6):
        mid[h - k : h + k + 1, 20 - k] = colour
    if not legal:  # a cross over the arrow
        for k in range(-5, 6):
            mid[h + k, 12 + k] = mid[h + k, 12 - k] = (200, 0, 0)
    return _png(np.concatenate([frames[0], mid, frames[1]], axis=1))


def part_moves(_: str) -> str:
    """The legal and refused moves as a grid of pictures."""
    out = ['<div class="grid" markdown>', ""]
    for fname, caption, *_ in MOVES + ILLEGAL:
        out += [f'![{caption}](moves/{fname}.png){{ width="260" }}', f"{caption}", ""]
    return "\n".join(out + ["</div>"])


# ------------------------------------------------------------------------------ rule language
def part_rule_errors(_: str) -> str:
    """Every loader error, shown as the loader prints it for a file with that mistake."""

    rows = ["| mistake | the loader says |", "|---|---|"]
    for what, text in RULE_ERRORS:
        message = str(_rule_error(what, text)).replace("|", "\\|")
        rows.append(f"| {what} | `{message}` |")
    return "\n".join(rows)


def _rule_error(what: str, text: str | bytes | Callable[[Path], contextlib.AbstractContextManager] | None):
    """The RuleFileError that loading this example raises (as file ``my.rules``)."""
    import tempfile

    from ca_env.rulelang import RuleFileError, load_rules, parse_rules

    try:
        if isinstance(text, str):
            parse_rules(text, source="my.rules")
        else:
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "my.rules"
                situation: contextlib.AbstractContextManager = contextlib.nullcontext()
                if isinstance(text, bytes):
                    path.write_bytes(text)
                elif text is not None:
                    situation = text(path)
                try:
                    with situation:
                        load_rules(path)
                except RuleFileError as exc:
                    exc.args = tuple(str(a).replace(str(path), "my.rules") for a in exc.args)
                    raise
    except RuleFileError as exc:
        return exc
    raise AssertionError(f"RULE_ERRORS example for {what!r} loads without an error")


def rule_error_sites() -> tuple[set[int], set[int]]:
    """(every ``raise RuleFileError`` of the loader and the compiler as (file, line), those the
    examples reach)."""
    import ast
    import traceback

    from ca_env.rulelang import compile as compiler
    from ca_env.rulelang import language

    sources = {Path(m.__file__).name: Path(m.__file__) for m in (language, compiler)}
    sites = set()
    for name, src in sources.items():
        for n in ast.walk(ast.parse(src.read_text(encoding="utf-8"))):
            if (
                isinstance(n, ast.Raise)
                and isinstance(n.exc, ast.Call)
                and getattr(n.exc.func, "id", "") == "RuleFileError"
            ):
                sites.add((name, n.lineno))
    hit = set()
    for what, text in RULE_ERRORS:
        exc = _rule_error(what, text)
        frames = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename) in sources.values()]
        hit.add((Path(frames[-1].filename).name, frames[-1].lineno))
    return sites, hit


def part_rule_file(name: str) -> str:
    """A shipped rule file, verbatim."""
    import importlib.resources

    text = (importlib.resources.files("ca_env.rulesets") / f"{name}.rules").read_text(encoding="utf-8")
    return f'```text title="rules/{name}.rules"\n{text.rstrip()}\n```'


def part_symbols(_: str) -> str:
    """The pattern symbols and the categories each accepts, from the loader's own table."""
    from ca_env.rulelang import language

    names = {0: "empty", 1: "obstacle"}
    meaning = {
        "@": "the current module (the centre of the pattern)",
        "#": "a module (any state)",
        ".": "empty: free space",
        "O": "an obstacle (the floor too)",
        "n": "no module: empty or obstacle",
        "X": "not empty: a module or an obstacle",
        "?": "anything (no test)",
    }
    table = language._symbol_table(("plain",))  # the docs read the loader's own table
    rows = ["| symbol | means | accepts |", "|---|---|---|"]
    for sym in ("@", "#", ".", "O", "n", "X", "?"):
        cats = ", ".join(names.get(c, "module") for c in sorted(table[sym]))
        rows.append(f"| `{sym}` | {meaning[sym]} | {cats} |")
    return "\n".join(rows)


# ---------------------------------------------------------------------------------- benchmark
def leaderboard_links() -> list[str]:
    """Files of leaderboard/ that LEADERBOARD.md links to (copied beside the benchmark page)."""
    md = LEADERBOARD / "LEADERBOARD.md"
    if not md.is_file():
        return []
    links = re.findall(r"\]\(([^)\s#]+)\)", md.read_text(encoding="utf-8"))
    rels = {link for link in links if "://" not in link and not link.endswith(".md")}
    for extra in ("velocity.png", "connectivity.png"):
        if (LEADERBOARD / extra).is_file():
            rels.add(extra)
    return sorted(r for r in rels if (LEADERBOARD / r).is_file())


def part_leaderboard(_: str) -> str:
    """leaderboard/LEADERBOARD.md as it is now, its headings two levels down."""
    md = LEADERBOARD / "LEADERBOARD.md"
    if not md.is_file():
        return "*No `leaderboard/LEADERBOARD.md` in this checkout: run `make run` to make one.*"
    text = md.read_text(encoding="utf-8")
    text = re.sub(r"^(#+) ", lambda m: "##" + m[1] + " ", text, flags=re.M)
    plots = [p for p in ("velocity.png", "connectivity.png") if (LEADERBOARD / p).is_file()]
    if plots and not any(p in text for p in plots):
        text += "\n\n### Plots\n\n" + "\n".join(f"![{p}]({p})" for p in plots) + "\n"
    return text


def part_docstring(module: str) -> str:
    """A module's docstring as Markdown (the scoring formula lives in ``ca_env.bench.scoring``)."""
    import importlib

    doc = inspect.cleandoc(importlib.import_module(module).__doc__ or "")
    first, _, rest = doc.partition("\n")
    rest = re.sub(
        r"::\n\n((?:    .*\n?|\n)+)",
        lambda m: ":\n\n```text\n" + textwrap.dedent(m[1]).strip() + "\n```\n",
        rest,
    )
    return _rst_to_md(f"*{first}*\n{rest}")


# ----------------------------------------------------------------------------------- verifier
def part_verify(arg: str) -> str:
    """``ca-env verify`` run now, and what it prints (the timings are this build machine's)."""
    import contextlib

    from ca_env.cli import main

    rules, shape, scheduler = arg.split(",")
    argv = ["verify", "--rules", rules, "--shape", shape, "--scheduler", scheduler, "--no-progress"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = main(argv)
    return "\n".join(
        ["```text", f"$ ca-env {' '.join(argv)}", buf.getvalue().rstrip(), f"$ echo $?\n{status}", "```"]
    )


def part_see_also_model(_: str) -> str:
    """A link to docs/model.md when another page of that name exists beside this one."""
    if (ROOT / "docs" / "model.md").is_file():
        return "See also [the model notes](../model.md)."
    return ""


def part_run_facts(_: str) -> str:
    """What `make run` does and writes, from the code: the default suite, its tasks and seeds,
    the reference policies, the database and board paths, the plots, the Makefile's extras."""
    from ca_env.bench import report
    from ca_env.bench.cli import DEFAULT_DB, DEFAULT_OUT
    from ca_env.bench.protocol import available_reference_policies
    from ca_env.bench.suite import DEFAULT_SUITE, get_suite

    suite = get_suite(DEFAULT_SUITE)
    seeds = sorted({len(t.seeds) for t in suite.tasks})
    cells = sum(len(t.seeds) for t in suite.tasks)
    extras = re.search(r"^EXTRAS \?= (\S+)", (ROOT / "Makefile").read_text(encoding="utf-8"), re.M)
    plots = [getattr(report, n) for n in sorted(dir(report)) if n.startswith("PLOT_")]
    refs = ", ".join(f"`{p}`" for p in available_reference_policies())
    return "\n".join(
        [
            f"`make run` evaluates the reference policies ({refs} and the shipped controllers of the "
            f"Makefile's lists) on suite **{suite.version}**, the default: {len(suite.tasks)} tasks, "
            f"{' or '.join(map(str, seeds))} seeds a task, {cells} cells a policy, under the paper's "
            f"random round-robin. Results go to `{DEFAULT_DB}` (seeded from the committed "
            f"`leaderboard/results.sqlite`, so only what changed is evaluated), the board to `{DEFAULT_OUT}/`; "
            "the committed `leaderboard/` changes only with `make leaderboard`. The Makefile installs the "
            f"extras `{extras[1] if extras else '?'}`.",
            "",
            "| file | what |",
            "|---|---|",
            f"| `{DEFAULT_DB}` | one row per policy x task x seed, with commit, env id, hardware and date; a killed run resumes |",
            f"| `{DEFAULT_OUT}/LEADERBOARD.md` | the ranking, the scoring formula, the tasks, the details per task |",
            f"| `{DEFAULT_OUT}/index.html` | the same as a page |",
            f"| `{DEFAULT_OUT}/leaderboard.json` | the board as data |",
            *(f"| `{DEFAULT_OUT}/{name}` | a plot of the board |" for name in plots),
            f"| `{DEFAULT_OUT}/gifs/` | the GIFs of the tasks |",
        ]
    )


PARTS = {
    "run-facts": part_run_facts,
    "see-also-model": part_see_also_model,
    "moves": part_moves,
    "rule-errors": part_rule_errors,
    "rule-file": part_rule_file,
    "symbols": part_symbols,
    "leaderboard": part_leaderboard,
    "docstring": part_docstring,
    "verify": part_verify,
}
