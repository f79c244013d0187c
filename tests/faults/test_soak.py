"""The soak test (issue #37, "What to build" 4): 200 expert sorting episodes in 2 worker processes,
one worker killed with SIGKILL at random three times. Every episode ends with a record, the run
writes summary.json, and each worker's memory stays flat.

    .venv/bin/python -m pytest -m soak -s tests/faults/test_soak.py

About half an hour on the project's 2-core machine. It runs only when selected with `-m soak`
(pyproject's addopts leave it out, and `-m slow` skips it). DIVLA_SOAK_EPISODES and
DIVLA_SOAK_SEED change the episode count and the random kill points; DIVLA_SOAK_REPORT names a
JSON file for the figures it prints (wall time, each worker's RSS at its start and end).

RSS is each record's `worker_rss_mb` (the worker's VmRSS after the episode). Flat: the median RSS
of the run's last 40 episodes is within 100 MB of the median of its first 40. It is per run, not
per worker process (a killed worker's replacement starts afresh); each episode frees its station
(Station.release, systems/lifetime.py), so each worker's own RSS, reported at its start and end,
should stay flat too, and episode_pool's recycling after RECYCLE_AFTER_JOBS is only a safety net.
"""

from __future__ import annotations

import json
import os
import random
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from divla_drake.episode_pool import RECYCLE_AFTER_JOBS
from divla_drake.results import read_episodes

pytestmark = [pytest.mark.soak, pytest.mark.slow]

EPISODES = int(os.environ.get("DIVLA_SOAK_EPISODES", "200"))
KILLS = 3
# Episodes at each end of the run whose median RSS is compared (at most two worker lifetimes),
# fewer in a shortened soak.
WINDOW = min(2 * RECYCLE_AFTER_JOBS, max(2, EPISODES // 5))
DIED = "warning: a worker process died (killed by SIGKILL"
FLAT_MB = 100.0


def _workers(pid: int) -> list:
    """The spawned worker processes of `pid` (not multiprocessing's resource tracker)."""
    import psutil

    return [c for c in psutil.Process(pid).children() if "spawn_main" in " ".join(c.cmdline())]


def _count(jsonl: Path) -> int:
    return len(read_episodes(jsonl)) if jsonl.exists() else 0


def _rss_report(records: list[dict]) -> dict:
    """Per worker process, in the order they started: episodes, and RSS after its first and its
    last episode."""
    report: dict[str, dict] = {}
    for rec in records:  # file order is finishing order
        w = report.setdefault(str(rec["worker_pid"]), {"episodes": 0, "rss_start_mb": rec["worker_rss_mb"]})
        w["episodes"] += 1
        w["rss_end_mb"] = rec["worker_rss_mb"]
    return report


def _kill_workers(proc, jsonl: Path, kill_after: list[int], rng, died: list) -> list[dict]:
    """At each record count in kill_after, SIGKILLs a random worker and waits for the run to say
    so (a worker being recycled at that moment is no busy worker: another is picked)."""
    killed = []
    for threshold in kill_after:
        while _count(jsonl) < threshold:
            assert proc.poll() is None, "the run ended before the kills"
            time.sleep(0.5)
        while True:
            workers = _workers(proc.pid)
            if not workers:  # both between a recycled worker and its replacement
                time.sleep(0.2)
                continue
            victim = rng.choice(workers)
            os.kill(victim.pid, signal.SIGKILL)
            deadline = time.monotonic() + 30
            while len(died) <= len(killed) and time.monotonic() < deadline:
                time.sleep(0.2)
            if len(died) > len(killed):
                killed.append({"after_records": threshold, "pid": victim.pid})
                break
    return killed


def test_soak_200_episodes_2_workers_3_kills(request, tmp_path):
    if "soak" not in (request.config.getoption("markexpr") or "") or "not soak" in request.config.getoption("markexpr"):
        pytest.skip("the soak test runs only when selected: pytest -m soak")
    pytest.importorskip("psutil")
    seed = int(os.environ.get("DIVLA_SOAK_SEED", str(int(time.time()))))
    rng = random.Random(seed)
    kill_after = sorted(rng.sample(range(EPISODES // 10, EPISODES - EPISODES // 10), KILLS))
    out = tmp_path / "soak"
    cmd = [sys.executable, "-m", "divla_drake.eval", "sorting", "--policy", "expert", "--setting", "seen",
           "--episodes", str(EPISODES), "--seed", "0", "--workers", "2", "--out", str(out), "--no-progress"]
    jsonl = out / "episodes.jsonl"
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    died: list[str] = []

    def drain():
        for line in proc.stderr:
            lines.append(line)
            if line.startswith(DIED):
                died.append(line)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        killed = _kill_workers(proc, jsonl, kill_after, rng, died)
        stdout, _ = proc.communicate(timeout=4 * 3600)
        reader.join(timeout=60)
    finally:
        proc.kill()
    stderr = "".join(lines)
    wall = time.monotonic() - t0
    assert proc.returncode == 0, stderr[-3000:]
    assert "Traceback" not in stderr
    assert stderr.count(DIED) == KILLS, stderr[-3000:]

    records = read_episodes(jsonl)
    assert sorted(r["seed"] for r in records) == list(range(EPISODES))  # every episode has its record
    assert [r for r in records if r["error"]] == []  # each killed episode ran again, to its end
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rows"][0]["episodes"] == EPISODES and summary["rows"][0]["failed_episodes"] == 0
    assert "manifest" in summary

    rss = [r["worker_rss_mb"] for r in records]  # file order is finishing order
    first, last = statistics.median(rss[:WINDOW]), statistics.median(rss[-WINDOW:])
    figures = {"wall_time_s": round(wall, 1), "episodes": EPISODES, "kill_seed": seed, "killed": killed,
               "recycle_after": RECYCLE_AFTER_JOBS, "placed": summary["rows"][0]["sorted"],
               "objects": summary["rows"][0]["objects"], "median_rss_first_mb": first,
               "median_rss_last_mb": last, "max_rss_mb": max(rss), "workers": _rss_report(records)}
    print("\nsoak:", json.dumps(figures, indent=1))
    if os.environ.get("DIVLA_SOAK_REPORT"):
        Path(os.environ["DIVLA_SOAK_REPORT"]).write_text(json.dumps(figures, indent=1) + "\n")
    assert abs(last - first) <= FLAT_MB, figures
