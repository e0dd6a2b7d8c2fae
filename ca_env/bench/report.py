"""Rank stored results and write the leaderboard: LEADERBOARD.md, index.html, plots, GIFs.

Scores are recomputed from the stored metrics with :mod:`ca_env.bench.scoring` every time, so
a change of formula re-ranks old runs without re-evaluating them.
"""

from __future__ import annotations

import html
import json
import math
from collections import defaultdict
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ca_env.bench import scoring
from ca_env.bench.suite import Suite

PLOT_VELOCITY = "velocity.png"
PLOT_CONNECTIVITY = "connectivity.png"
GIF_DIR = "gifs"


@dataclass
class TaskResult:
    """One policy on one task, averaged over the seeds stored."""

    seeds: int
    score: float
    velocity: float
    passed_share: float | None  # None on tasks without obstacle
    pass_round: float | None  # mean over passing seeds
    connected_share: float
    splits: float
    largest_final: float
    deadlocks: int  # seeds that deadlocked


@dataclass
class PolicyResult:
    policy: str
    tasks: dict[str, TaskResult] = field(default_factory=dict)
    score: float = float("nan")
    complete: bool = False
    evaluators: tuple[str, ...] = ()


@dataclass
class Board:
    suite: Suite
    policies: list[PolicyResult]  # ranked
    rows: int
    commits: list[str]
    hardware: list[str]
    dates: tuple[str, str] | None

    def as_json(self) -> dict[str, Any]:
        return {
            "suite": self.suite.version,
            "suite_hash": self.suite.hash,
            "rows": self.rows,
            "commits": self.commits,
            "hardware": self.hardware,
            "dates": list(self.dates) if self.dates else None,
            "tasks": [t.name for t in self.suite.tasks],
            "ranking": [
                {
                    "rank": i + 1,
                    "policy": p.policy,
                    "score": p.score,
                    "complete": p.complete,
                    "evaluators": list(p.evaluators),
                    "tasks": {name: tr.__dict__ for name, tr in p.tasks.items()},
                }
                for i, p in enumerate(self.policies)
            ],
        }


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def build_board(suite: Suite, rows: list[dict[str, Any]]) -> Board:
    """Aggregate the rows of one suite version (and its current hash) into a ranked board."""
    rows = [r for r in rows if r["suite"] == suite.version and r["suite_hash"] == suite.hash]
    known = {t.name for t in suite.tasks}
    by_cell: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    evaluators: dict[str, set[str]] = defaultdict(set)
    for r in rows:
        if r["task"] in known:
            by_cell[(r["policy"], r["task"])].append(r)
            evaluators[r["policy"]].add(r["evaluator"])
    results: dict[str, PolicyResult] = {}
    for (policy, task_name), cell_rows in by_cell.items():
        task = suite.task(task_name)
        obstacle = task.pass_x is not None
        scores = [
            scoring.cell_score(
                r["velocity"],
                task.v_ref,
                r["rounds"],
                r["connected_share"],
                r["largest_final"],
                r["splits"],
                obstacle,
                r["pass_round"],
            )
            for r in cell_rows
        ]
        passing = [r["pass_round"] for r in cell_rows if r["pass_round"] is not None]
        results.setdefault(policy, PolicyResult(policy)).tasks[task_name] = TaskResult(
            seeds=len(cell_rows),
            score=_mean(scores),
            velocity=_mean([r["velocity"] for r in cell_rows]),
            passed_share=len(passing) / len(cell_rows) if obstacle else None,
            pass_round=_mean(passing) if passing else None,
            connected_share=_mean([r["connected_share"] for r in cell_rows]),
            splits=_mean([r["splits"] for r in cell_rows]),
            largest_final=_mean([r["largest_final"] for r in cell_rows]),
            deadlocks=sum(r["deadlock_round"] is not None for r in cell_rows),
        )
    for p in results.values():
        p.score = _mean([tr.score for tr in p.tasks.values()])
        p.complete = all(t.name in p.tasks and p.tasks[t.name].seeds == len(t.seeds) for t in suite.tasks)
        p.evaluators = tuple(sorted(evaluators[p.policy]))
    ranked = sorted(results.values(), key=lambda p: (not p.complete, -p.score, p.policy))
    dates = sorted(r["date"] for r in rows)
    return Board(
        suite=suite,
        policies=ranked,
        rows=len(rows),
        commits=sorted({r["git_commit"] for r in rows}),
        hardware=sorted({r["hardware"] for r in rows}),
        dates=(dates[0], dates[-1]) if dates else None,
    )


def _fmt(x: float | None, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


def format_table(board: Board) -> str:
    """The ranked table as plain text (``ca-env bench show``)."""
    tasks = [t.name for t in board.suite.tasks]
    header = ["#", "policy", "score", *tasks]
    lines = [header]
    for i, p in enumerate(board.policies):
        rank = str(i + 1) if p.complete else f"({i + 1})"
        lines.append(
            [rank, p.policy, _fmt(p.score)] + [_fmt(p.tasks[t].score) if t in p.tasks else "-" for t in tasks]
        )
    widths = [max(len(row[c]) for row in lines) for c in range(len(header))]
    out = [
        f"suite {board.suite.version} (hash {board.suite.hash}), {board.rows} rows; "
        "score per task = mean over seeds; (n) = incomplete"
    ]
    for row in lines:
        out.append(
            "  ".join(
                cell.rjust(w) if j != 1 else cell.ljust(w)
                for j, (cell, w) in enumerate(zip(row, widths, strict=True))
            )
        )
    return "\n".join(out)


def _formula_md() -> str:
    return (
        "```\n"
        "progress = clip(velocity / v_ref, -1, 2)                 (flat tasks)\n"
        "progress = clip(velocity / v_ref, -1, 2) + pass_score    (obstacle tasks)\n"
        "    pass_score = 1 - (pass_round - 1) / rounds  if the whole robot passed, else 0\n"
        "intact   = connected_share * largest_final\n"
        "score    = 100 * progress * intact - 100 * [splits > 0] - 10 * min(splits, 10)\n"
        "```\n"
        "`v_ref = 1/(3h+1)` (the caterpillar's speed on flat ground for robot height h). "
        "One split costs 110 points: a robot that ever falls apart ranks below one that stays whole "
        "and goes nowhere (`stay` scores 0). A policy's task score is the mean over the task's seeds; "
        "its score is the mean over all tasks."
    )


def write_markdown(board: Board, path: Path, gifs: dict[str, str], command: str) -> None:
    suite = board.suite
    tasks = [t.name for t in suite.tasks]
    lines = [
        f"# Leaderboard: suite {suite.version}",
        "",
        f"Suite `{suite.version}` (task hash `{suite.hash}`), {len(tasks)} tasks, "
        f"{board.rows} stored results. Every policy is evaluated the same way: the paper's random "
        "round-robin (each module observes at its own turn), fixed seeds, a fixed number of rounds per task.",
        "",
        f"Reproduce: `{command}`",
        "",
        "## Ranking",
        "",
        "| # | policy | score | " + " | ".join(tasks) + " |",
        "|---|---|---:|" + "---:|" * len(tasks),
    ]
    for i, p in enumerate(board.policies):
        rank = str(i + 1) if p.complete else f"({i + 1})"
        cells = [_fmt(p.tasks[t].score) if t in p.tasks else "-" for t in tasks]
        lines.append(f"| {rank} | {p.policy} | {_fmt(p.score)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "(n): not every cell of the suite stored for that policy.",
        "",
        "## Score",
        "",
        _formula_md(),
        "",
    ]
    lines += [
        "## Tasks",
        "",
        "| task | env id | robot | terrain | rounds | seeds | passed at x >= | best policy |",
        "|---|---|---|---|---:|---|---:|---|",
    ]
    best = best_policies(board)
    for t in suite.tasks:
        gif = f" ([gif]({gifs[t.name]}))" if t.name in gifs else ""
        lines.append(
            f"| {t.name} | `{t.env_id}` | {t.shape} | `{t.terrain_spec}` | {t.rounds} | "
            f"{','.join(map(str, t.seeds))} | {t.pass_x if t.pass_x is not None else '-'} | "
            f"{best.get(t.name, '-')}{gif} |"
        )
    lines += [
        "",
        "## Details per task",
        "",
        "velocity: cells east per round; passed: share of seeds whose whole robot passed the obstacle "
        "(mean round when it did); connected: share of rounds in one piece; splits: mean per run; "
        "largest: largest piece at the end, share of modules; deadlocks: seeds that deadlocked.",
        "",
        "| task | policy | score | velocity | passed | connected | splits | largest | deadlocks |",
        "|---|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for t in suite.tasks:
        for p in board.policies:
            tr = p.tasks.get(t.name)
            if tr is None:
                continue
            passed = "-"
            if tr.passed_share is not None:
                passed = f"{tr.passed_share:.0%}" + (f" (r{tr.pass_round:.0f})" if tr.pass_round else "")
            lines.append(
                f"| {t.name} | {p.policy} | {_fmt(tr.score)} | {tr.velocity:.4f} | {passed} | "
                f"{tr.connected_share:.3f} | {tr.splits:.1f} | {tr.largest_final:.2f} | {tr.deadlocks}/{tr.seeds} |"
            )
    lines += [
        "",
        "## Plots",
        "",
        f"![velocity per task]({PLOT_VELOCITY})",
        "",
        f"![connectivity]({PLOT_CONNECTIVITY})",
        "",
    ]
    lines += [
        "## Provenance",
        "",
        f"- commits: {', '.join(f'`{c}`' for c in board.commits) or '-'}",
        f"- hardware: {'; '.join(board.hardware) or '-'}",
        f"- evaluated: {board.dates[0]} .. {board.dates[1]}" if board.dates else "- evaluated: -",
        "- evaluators: " + ", ".join(f"{p.policy}: {'/'.join(p.evaluators)}" for p in board.policies),
        "",
    ]
    path.write_text("\n".join(lines), encoding="utf-8")


_SORT_JS = """
(function () {
  var table = document.getElementById('leaderboard');
  var body = table.tBodies[0];
  function key(cell) {
    var v = cell.getAttribute('data-value');
    var n = parseFloat(v);
    return isNaN(n) ? v : n;
  }
  function sortBy(col, descending) {
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = key(a.cells[col]), y = key(b.cells[col]);
      if (x === y) return 0;
      if (typeof x === 'number' && typeof y === 'number') return descending ? y - x : x - y;
      return descending ? String(y).localeCompare(String(x)) : String(x).localeCompare(String(y));
    });
    rows.forEach(function (r) { body.appendChild(r); });
    var heads = table.tHead.rows[0].cells;
    for (var i = 0; i < heads.length; i++) heads[i].removeAttribute('aria-sort');
    heads[col].setAttribute('aria-sort', descending ? 'descending' : 'ascending');
    table.setAttribute('data-sorted-by', heads[col].getAttribute('data-key'));
  }
  var heads = table.tHead.rows[0].cells;
  for (var i = 0; i < heads.length; i++) {
    (function (col) {
      heads[col].addEventListener('click', function () {
        var now = heads[col].getAttribute('aria-sort');
        sortBy(col, now !== 'descending');
      });
    })(i);
  }
  sortBy(2, true);
})();
"""

_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: right; }
th { background: #f0f0f0; cursor: pointer; user-select: none; }
th[aria-sort=descending]::after { content: " \\25BC"; }
th[aria-sort=ascending]::after { content: " \\25B2"; }
td.name, th.name { text-align: left; }
td.neg { color: #b00; }
img { max-width: 100%; }
.gifs img { display: block; margin-bottom: 0.3em; image-rendering: pixelated; }
"""


def write_html(board: Board, path: Path, gifs: dict[str, str]) -> None:
    suite = board.suite
    tasks = suite.tasks
    e = html.escape
    head = [
        '<th data-key="rank">#</th>',
        '<th class="name" data-key="policy">policy</th>',
        '<th data-key="score">score</th>',
    ]
    head += [f'<th data-key="{e(t.name)}" title="{e(t.description)}">{e(t.name)}</th>' for t in tasks]
    body = []
    for i, p in enumerate(board.policies):
        cells = [
            f'<td data-value="{i + 1}">{i + 1 if p.complete else f"({i + 1})"}</td>',
            f'<td class="name" data-value="{e(p.policy)}">{e(p.policy)}</td>',
            f'<td data-value="{p.score:.6g}" class="{"neg" if p.score < 0 else ""}">{_fmt(p.score)}</td>',
        ]
        for t in tasks:
            tr = p.tasks.get(t.name)
            if tr is None:
                cells.append('<td data-value="-1e9">-</td>')
            else:
                tip = (
                    f"velocity {tr.velocity:.4f}, connected {tr.connected_share:.3f}, splits {tr.splits:.1f}"
                )
                cls = "neg" if tr.score < 0 else ""
                cells.append(
                    f'<td data-value="{tr.score:.6g}" class="{cls}" title="{e(tip)}">{_fmt(tr.score)}</td>'
                )
        body.append(f'<tr data-policy="{e(p.policy)}">' + "".join(cells) + "</tr>")
    gif_html = "".join(
        f'<figure><img src="{e(src)}" alt="{e(name)}"><figcaption>{e(name)}: {e(best_policies(board).get(name, ""))}</figcaption></figure>'
        for name, src in gifs.items()
    )
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>ca_env leaderboard, suite {e(suite.version)}</title>
<style>{_CSS}</style></head>
<body>
<h1>Leaderboard: suite {e(suite.version)}</h1>
<p>Task hash <code>{e(suite.hash)}</code>, {board.rows} stored results. Random round-robin, fixed seeds, fixed rounds per task.
Click a column to sort. Score formula: see <a href="LEADERBOARD.md">LEADERBOARD.md</a>.</p>
<table id="leaderboard"><thead><tr>{"".join(head)}</tr></thead>
<tbody>{"".join(body)}</tbody></table>
<h2>Plots</h2>
<img src="{PLOT_VELOCITY}" alt="velocity per task"><img src="{PLOT_CONNECTIVITY}" alt="connectivity per task">
<h2>Best policy per task</h2><div class="gifs">{gif_html}</div>
<script>{_SORT_JS}</script>
</body></html>
"""
    path.write_text(page, encoding="utf-8")


def best_policies(board: Board) -> dict[str, str]:
    """task -> the policy with the highest task score (ties: the better-ranked policy)."""
    out: dict[str, str] = {}
    for t in board.suite.tasks:
        scored = [
            (p.tasks[t.name].score, -i, p.policy) for i, p in enumerate(board.policies) if t.name in p.tasks
        ]
        if scored:
            out[t.name] = max(scored)[2]
    return out


def write_plots(board: Board, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t.name for t in board.suite.tasks]
    policies = board.policies
    width = 0.8 / max(1, len(policies))
    for filename, attr, ylabel, title in (
        (PLOT_VELOCITY, "velocity", "velocity (cells east / round)", "Mean eastward velocity per task"),
        (PLOT_CONNECTIVITY, "connected_share", "share of rounds in one piece", "Connectivity per task"),
    ):
        fig, ax = plt.subplots(figsize=(10, 3.6), dpi=80)
        for k, p in enumerate(policies):
            xs = [i + (k - (len(policies) - 1) / 2) * width for i in range(len(tasks))]
            ys = [getattr(p.tasks[t], attr) if t in p.tasks else float("nan") for t in tasks]
            ax.bar(xs, ys, width=width, label=p.policy)
        ax.set_xticks(range(len(tasks)))
        ax.set_xticklabels(tasks, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.axhline(0, color="black", linewidth=0.6)
        ax.legend(fontsize=7, ncol=min(6, len(policies)))
        fig.tight_layout()
        fig.savefig(out / filename)
        plt.close(fig)


def trusted_policies(rows: list[dict]) -> set[str]:
    """The policies of ``rows`` whose file (or built-in rule text) still hashes to the digest
    stored in every one of their rows: a database names paths, and re-running a path it names is
    only as safe as the file there, so the report re-runs only what was benchmarked."""
    from ca_env.bench.protocol import policy_digest

    stored: dict[str, set[str]] = defaultdict(set)
    for r in rows:
        stored[r["policy"]].add(r["policy_digest"])
    trusted = set()
    for policy, digests in stored.items():
        path = Path(policy)
        if not path.is_file() and (path.exists() or "/" in policy or "\\" in policy):
            continue  # a directory or a missing path: hashing it would mean loading it
        try:
            if digests == {policy_digest(policy)}:
                trusted.add(policy)
        except (OSError, ValueError):  # gone or unreadable: nothing to re-run
            pass
    return trusted


def write_gifs(
    board: Board, out: Path, frames: int = 30, cell_px: int = 3, trusted: Collection[str] | None = None
) -> dict[str, str]:
    """One small GIF per task of its best policy on the task's first seed; task -> relative path.

    With ``trusted``, a best policy outside it gets no GIF (it is not loaded at all)."""
    from ca_env.bench.protocol import evaluate, resolve_policy
    from ca_env.core.render import frame_ranges, render_rgb, save_gif

    gif_dir = out / GIF_DIR
    gif_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}
    for name, policy_spec in best_policies(board).items():
        if trusted is not None and policy_spec not in trusted:
            continue
        task = board.suite.task(name)
        result = evaluate(
            resolve_policy(policy_spec), task, task.seeds[0], snapshot_every=max(1, task.rounds // frames)
        )
        positions = [p for p, _ in result.snapshots]
        xr, yr = frame_ranges(positions, result.terrain)
        images = [
            render_rgb(p, s, result.terrain, cell_px=cell_px, x_range=xr, y_range=yr)
            for p, s in result.snapshots
        ]
        rel = f"{GIF_DIR}/{name}.gif"
        save_gif(images, out / rel, fps=8)
        written[name] = rel
    return written


def write_report(
    board: Board,
    out: str | Path,
    command: str,
    gifs: bool = True,
    plots: bool = True,
    trusted: Collection[str] | None = None,
) -> list[Path]:
    """Write every leaderboard output under ``out``; returns the files written. The GIFs re-run
    policies: only those in ``trusted`` when given (see :func:`trusted_policies`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    gif_paths = write_gifs(board, out, trusted=trusted) if gifs else {}
    files += [out / p for p in gif_paths.values()]
    if plots:
        write_plots(board, out)
        files += [out / PLOT_VELOCITY, out / PLOT_CONNECTIVITY]
    write_markdown(board, out / "LEADERBOARD.md", gif_paths, command)
    write_html(board, out / "index.html", gif_paths)
    (out / "leaderboard.json").write_text(
        json.dumps(board.as_json(), indent=1, sort_keys=True) + "\n", encoding="utf-8"
    )
    files += [out / "LEADERBOARD.md", out / "index.html", out / "leaderboard.json"]
    return files
