"""``table FILE``: issue #38's speed table from one ``bench all --json FILE`` run, into the README.

Each figure is read from the run's summary (none is typed in by hand); one the run lacks reads
"not in FILE". The README holds the table between two marker comments, so regenerating it
replaces only that block: ``python -m divla_drake.bench table bench.json --readme README.md``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

START, END = "<!-- bench-table:start -->", "<!-- bench-table:end -->"


def _row(rows: list[dict], **match) -> dict | None:
    return next((r for r in rows if all(str(r.get(k, "")).startswith(str(v)) for k, v in match.items())), None)


def _sim(res, i):
    rows = res.get("sim", {}).get("rows", [])
    if len(rows) <= i:
        return None
    r = rows[i]
    return f"{r['overhead']:.2f}x (RTF {r['project_rtf']:.2f} vs bare Drake replaying its commands {r['replay_rtf']:.2f})"


def _render(res):
    rows = res.get("render", {}).get("rows", [])
    if not rows:
        return None
    tick = rows[-1]
    parts = f" ({tick['parts_ms']:.1f} ms drawing Drake's own primitive parts)" if "parts_ms" in tick else ""
    return f"{tick['median_ms']:.1f} ms{parts}"


def _tiny(res):
    r = _row(res.get("policy", {}).get("rows", []), config="tiny", mode="reasoning")
    return None if r is None else f"{r['median_ms']:.1f} ms ({r['actions_per_s']:.0f} actions/s)"


def _default(res):
    r = _row(res.get("policy", {}).get("policies", []), policy="divla_tiny", kind="PixelPolicy")
    return None if r is None else f"{r['median_ms']:.1f} ms ({r['actions_per_s']:.0f} actions/s)"


def _contact(res):
    c = res.get("contact")
    if not c:
        return None
    text = f"{c['median_rtf']:.2f} ({c['placed']} of {c['objects']} placed, {c['episodes']} episodes)"
    b = c.get("before_2026_12_24")
    return text if not b else text + f"; {b['median_rtf']:.2f} with the physics before 2026-12-24"


def _eval(res):
    r = _row(res.get("eval", {}).get("rows", []), workers=2)
    return None if r is None else f"{r['episodes_per_min']:.1f} episodes/min"


def _memory(res):
    r = _row(res.get("eval", {}).get("rows", []), workers=2)
    if r is None or r.get("rss_mb_per_episode") is None:
        return None
    return f"{r['rss_mb_per_episode']:+.1f} MiB per episode (over {r['episodes']} episodes a worker pair)"


# (figure, reader of the `bench all` results, goal), in the issue's order.
FIGURES: list[tuple[str, Callable[[dict], str | None], str]] = [
    ("project overhead over bare Drake, same scene, no cameras", lambda r: _sim(r, 0), "<= 1.10x"),
    ("project overhead over bare Drake, same scene, 3 cameras", lambda r: _sim(r, 1), "<= 1.05x"),
    ("one 3-camera render tick, 224 px (bare Drake)", _render, "<= 20 ms"),
    ("DiVLA-tiny query with 12 reasoning tokens, 2 threads", _tiny, "<= 50 ms (>= 160 actions/s)"),
    ("sorting default (`divla_tiny`, pixel DiVLA) query from the home pose", _default, "<= 50 ms"),
    ("cluttered sorting, expert, real-time factor", _contact, ">= 1.5"),
    ("expert evaluation on `seen`, 2 workers", _eval, ">= 16 episodes/min"),
    ("worker memory (RSS slope)", _memory, "flat within 100 MB over 1000 episodes"),
]


def render_table(summary: dict[str, Any], source: str) -> str:
    """The markdown table (with its date and machine line) of a ``bench all`` summary."""
    if summary.get("benchmark") != "all":
        raise ValueError(f"{source} is a `bench {summary.get('benchmark')}` summary; the table needs "
                         f"`python -m divla_drake.bench all --json {source}`")
    m, res = summary["machine"], summary["results"]
    load = m.get("load_1min")
    lines = [f"From `python -m divla_drake.bench all --json {source}` ({m['date']}, {m['cpu']}, "
             f"{m['cores']} cores, drake {m['drake']}, torch {m['torch']}"
             f"{'' if load is None else f', load {load:.1f} at the start'}); regenerate with "
             f"`python -m divla_drake.bench table FILE --readme README.md`.", "",
             "| figure | measured | goal (issue #38) |", "| --- | --- | --- |"]
    for name, read, goal in FIGURES:
        lines.append(f"| {name} | {read(res) or f'not in {Path(source).name}'} | {goal} |")
    scaling = res.get("scaling")
    if scaling:
        lines += ["", f"Scaling (expert, `seen`, {scaling['rows'][0]['episodes']} episodes a run, start-up included; "
                      f"efficiency against N x the 1-process rate):", "",
                  "| how | N | episodes/min | efficiency |", "| --- | --- | --- | --- |"]
        lines += [f"| {r['how']} | {r['workers']} | {r['episodes_per_min']:.1f} | {r['efficiency']:.0%} |"
                  for r in scaling["rows"]]
    return "\n".join(lines)


def write_readme(readme: Path, table: str) -> None:
    """Replaces the block between the markers (which must be there, once each)."""
    text = readme.read_text()
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise ValueError(f"{readme} needs one {START} line and one {END} line after it, where the table goes")
    head, rest = text.split(START)
    _, tail = rest.split(END)
    readme.write_text(f"{head}{START}\n{table}\n{END}{tail}")


def run_table(path: Path, readme: Path | None) -> str:
    from divla_drake.cli import UsageError

    try:
        summary = json.loads(Path(path).read_text())
        table = render_table(summary, str(path))
    except FileNotFoundError:
        raise UsageError(f"{path} does not exist; write it with python -m divla_drake.bench all --json {path}") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise UsageError(f"{path} is not a readable `bench all --json` summary ({e})") from None
    if readme is not None:
        try:
            write_readme(readme, table)
        except (OSError, ValueError) as e:
            raise UsageError(str(e)) from None
    return table
