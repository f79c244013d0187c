"""Network faults against the policy server, on loopback (issue #37, "What to build" 4): refused
connections, a server that is killed or frozen (SIGSTOP) before or during a run, slow replies,
and replies that are garbage or break the protocol.

Each case runs `python -m divla_drake.eval sorting --policy ws://...` in a subprocess against a
server subprocess the test started: either the real `python -m divla_drake.serve` on an
untrained checkpoint, or FAKE_SERVER below, a few lines of websockets that misbehave on purpose.
A fault found at the start (the metadata) is one `error:` line and exit 2 with --out untouched; a
fault during the run is each affected episode's `error` record, the run going on to write
summary.json. Nothing hangs: every case ends within its time bound, and never with a Traceback.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from cli_checks import assert_exit_2

from divla_drake.results import read_episodes

pytest.importorskip("divla_drake.systems.remote_policy", reason="needs pip install 'divla_drake[serve]'")

HINT = "is `python -m divla_drake.serve` running?"
# Episodes end after 0.6 + 1 + 1 s per object of simulated time: a few policy queries each.
SHORT = "sorting:\n  time_limit_base: 1.0\n  time_limit_per_object: 1.0\n"
TIMEOUT_S = 240

# A websocket server that speaks the protocol (systems/remote_policy.py) wrongly, as MODE says.
FAKE_SERVER = r'''
import asyncio, json, sys
import numpy as np
from divla_drake.systems.remote_policy import packb, unpackb

mode, home = sys.argv[1], np.array(json.loads(sys.argv[2]), np.float32)
META = {"type": "metadata", "camera_names": ["front", "side", "wrist"], "n_action_steps": 8,
        "image_size": 224, "action_dim": 8, "state_dim": 8, "horizon": 16, "checkpoint": "fake"}
FIRST = {"garbage_metadata": b"\xc1\xc1 not msgpack", "text_metadata": "hello",
         "list_metadata": packb([1, 2, 3]), "truncated_metadata": packb(META)[:20],
         "metadata_without_cameras": packb({k: v for k, v in META.items() if k != "camera_names"}),
         "metadata_without_steps": packb({k: v for k, v in META.items() if k != "n_action_steps"}),
         "wrong_first_type": packb({"type": "infer"}), "error_on_connect": packb({"type": "error", "error": "busy"}),
         "zero_action_steps": packb({**META, "n_action_steps": 0}),
         "cameras_not_a_list": packb({**META, "camera_names": "front"}),
         "other_cameras": packb({**META, "camera_names": ["top", "side", "wrist"]})}


def chunk(value=None):
    actions = np.tile(home, (16, 1))
    if value is not None:
        actions[:] = value
    return {"type": "infer", "actions": actions, "reasoning": "holding", "nan_count": int(value is not None)}


REPLIES = {"garbage_reply": b"\xc1 garbage", "text_reply": "text", "int_reply": packb(7),
           "reply_without_actions": packb({"type": "infer", "reasoning": ""}),
           "reply_of_wrong_type": packb({"type": "reset", "seed": 0}),
           "error_reply": packb({"type": "error", "error": "RuntimeError: the model exploded"}),
           "wrong_shape": packb({**chunk(), "actions": np.zeros((16, 3), np.float32)}),
           "empty_chunk": packb({**chunk(), "actions": np.zeros((0, 8), np.float32)}),
           "nan_actions": packb(chunk(float("nan"))), "inf_actions": packb(chunk(float("inf")))}


async def handle(ws):
    await ws.send(FIRST.get(mode, packb(META)))
    async for data in ws:
        message = unpackb(data)
        if message["type"] == "reset":
            await ws.send(packb({"type": "reset", "seed": message["seed"]}))
        elif mode == "close_on_infer":
            await ws.close()
            return
        elif mode in ("silent", "slow_past_timeout", "slow_within_timeout"):
            await asyncio.sleep({"silent": 3600, "slow_past_timeout": 4.0, "slow_within_timeout": 0.3}[mode])
            await ws.send(packb(chunk()))
        else:
            await ws.send(REPLIES.get(mode, packb(chunk())))


async def raw(reader, writer):
    if mode == "http_404":
        await reader.read(1000)
        writer.write(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n\r\n")
        await writer.drain()
    elif mode == "garbage_handshake":
        writer.write(b"\x00\xff garbage instead of a handshake\r\n\r\n")
        await writer.drain()
    else:  # accepts and never speaks
        await asyncio.sleep(3600)
    writer.close()


async def main():
    if mode in ("http_404", "garbage_handshake", "no_handshake", "close_at_once"):
        if mode == "close_at_once":
            server = await asyncio.start_server(lambda r, w: w.close(), "127.0.0.1", 0)
        else:
            server = await asyncio.start_server(raw, "127.0.0.1", 0)
    else:
        from websockets.asyncio.server import serve

        server = await serve(handle, "127.0.0.1", 0, compression=None, max_size=2**26)
    print(f"ws://127.0.0.1:{server.sockets[0].getsockname()[1]}", flush=True)
    await asyncio.Future()


asyncio.run(main())
'''


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def home_action():
    from divla_drake.robots.rig import PandaRig

    return [float(v) for v in PandaRig().home_action()]


@pytest.fixture()
def short(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text(SHORT)
    return path


@contextmanager
def server(args: list[str], log: Path, *, start_timeout_s: float = 120.0):
    """A server subprocess that prints its ws:// URL on its first line; killed afterwards."""
    with log.open("w") as err:
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            deadline, url = time.monotonic() + start_timeout_s, None
            while url is None:
                assert time.monotonic() < deadline and proc.poll() is None, f"no server: {log.read_text()}"
                if select.select([proc.stdout], [], [], 1.0)[0]:
                    match = re.search(r"ws://127\.0\.0\.1:\d+", proc.stdout.readline())
                    url = match.group(0) if match else None
            yield proc, url
        finally:
            with contextlib.suppress(OSError):
                os.kill(proc.pid, signal.SIGCONT)  # a frozen server must be able to die
            proc.kill()
            proc.wait(timeout=30)


def fake(mode: str, home_action, tmp_path):
    return server([sys.executable, "-c", FAKE_SERVER, mode, json.dumps(home_action)], tmp_path / "fake.log",
                  start_timeout_s=60)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from divla_drake.models.divla.testing import make_untrained_checkpoint

    return make_untrained_checkpoint(tmp_path_factory.mktemp("ckpt") / "divla_tiny_untrained")


def real(checkpoint, tmp_path):
    return server([sys.executable, "-m", "divla_drake.serve", "--policy", str(checkpoint), "--port", "0",
                   "--threads", "1"], tmp_path / "serve.log")


def eval_cmd(url: str, out: Path, short: Path, *, timeout_s: float | None = 1.5, episodes: int = 2,
             workers: int = 1):
    """`eval` against the server at url, with the client timeout ?timeout_s= (None: url as it is)."""
    spec = url if timeout_s is None else f"{url}?timeout_s={timeout_s:g}"
    return [sys.executable, "-m", "divla_drake.eval", "sorting", "--policy", spec,
            "--setting", "seen", "--episodes", str(episodes), "--seed", "1", "--scenario-file", str(short),
            "--workers", str(workers), "--out", str(out), "--no-progress"]


def run_eval(cmd) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
    return proc, time.monotonic() - t0


def assert_run_went_on(proc: subprocess.CompletedProcess, out: Path, episodes: int) -> list[dict]:
    """Exit 0, no traceback, one record per episode and summary.json; returns the records."""
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])
    records = read_episodes(out / "episodes.jsonl")
    assert sorted(r["seed"] for r in records) == list(range(1, episodes + 1))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rows"][0]["episodes"] == episodes
    return records


def prepared_out(tmp_path: Path) -> tuple[Path, dict]:
    """An --out holding a file of the user's, and its hashes."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    return out, tree_hashes(out)


# -- faults found before any episode: one line, exit 2, --out untouched ----------------------------
START_CASES = [
    ("garbage_metadata", ["not a msgpack message", "is it a divla_drake.serve server?"]),
    ("truncated_metadata", ["not a msgpack message"]),
    ("text_metadata", ["sent a text frame"]),
    ("list_metadata", ["sent a msgpack list, not a message"]),
    ("metadata_without_cameras", ["metadata without camera_names"]),
    ("metadata_without_steps", ["metadata without n_action_steps"]),
    ("wrong_first_type", ["sent a 'infer' message, expected 'metadata'"]),
    ("error_on_connect", ["refused the request: busy"]),
    ("zero_action_steps", ["n_action_steps=0", "not a positive integer"]),
    ("cameras_not_a_list", ["camera_names='front'", "not a list of names"]),
    ("other_cameras", ["['top', 'side', 'wrist']", "use a scenario with those cameras"]),
    ("http_404", ["did not answer within 1.5 s", HINT]),
    ("garbage_handshake", ["did not answer within 1.5 s", HINT]),
    ("no_handshake", ["did not answer within 1.5 s", HINT]),
    ("close_at_once", ["did not answer within 1.5 s", HINT]),
]


@pytest.mark.parametrize("mode, words", START_CASES, ids=[c[0] for c in START_CASES])
def test_a_broken_server_at_the_start_is_one_line_exit_2(mode, words, home_action, tmp_path, short):
    out, before = prepared_out(tmp_path)
    with fake(mode, home_action, tmp_path) as (_, url):
        proc, wall = run_eval(eval_cmd(url, out, short))
    assert_exit_2(proc, *words)
    assert wall < 60
    assert tree_hashes(out) == before


def test_connection_refused_is_one_line_exit_2(tmp_path, short):
    with socket.socket() as s:  # a port that nothing listens on once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out, before = prepared_out(tmp_path)
    proc, wall = run_eval(eval_cmd(f"ws://127.0.0.1:{port}", out, short, timeout_s=1))
    assert_exit_2(proc, f"policy server ws://127.0.0.1:{port} did not answer within 1 s", HINT)
    assert wall < 60 and tree_hashes(out) == before


@pytest.mark.parametrize("spec, words", [
    ("ws://127.0.0.1:1?timeout_s=0", ["timeout_s must be > 0"]),
    ("ws://127.0.0.1:1?timeout_s=soon", ["timeout_s must be a number"]),
    ("ws://127.0.0.1:1?retries=3", ["unknown option(s) ['retries']"]),
    ("ws://127.0.0.1:99999", ["has a bad port"]),
    ("ws://:8000", ["must look like ws://HOST:PORT"]),
])
def test_a_bad_server_url_is_one_line_exit_2(spec, words, tmp_path, short):
    out, before = prepared_out(tmp_path)
    proc, _ = run_eval(eval_cmd(spec, out, short, timeout_s=None))
    assert_exit_2(proc, *words)
    assert tree_hashes(out) == before


@pytest.mark.slow
def test_a_server_frozen_before_the_run_is_one_line_exit_2(checkpoint, tmp_path, short):
    out, before = prepared_out(tmp_path)
    with real(checkpoint, tmp_path) as (proc, url):
        os.kill(proc.pid, signal.SIGSTOP)
        result, wall = run_eval(eval_cmd(url, out, short))
    assert_exit_2(result, f"{url} did not answer within 1.5 s", HINT)
    assert wall < 60 and tree_hashes(out) == before


# -- faults during the run: the episode's error record, the run going on ---------------------------
RUN_CASES = [
    ("garbage_reply", "not a msgpack message"),
    ("text_reply", "sent a text frame"),
    ("int_reply", "sent a msgpack int, not a message"),
    ("reply_without_actions", "an infer reply without actions"),
    ("reply_of_wrong_type", "sent a 'reset' message, expected 'infer'"),
    ("error_reply", "refused the request: RuntimeError: the model exploded"),
    ("wrong_shape", "policy returned actions of shape (16, 3), expected (H>0, 8)"),
    ("empty_chunk", "policy returned actions of shape (0, 8)"),
    ("silent", "did not answer within 1.5 s"),
    ("slow_past_timeout", "did not answer within 1.5 s"),
    ("close_on_infer", "closed the connection"),
]


@pytest.mark.slow
@pytest.mark.parametrize("mode, words", RUN_CASES, ids=[c[0] for c in RUN_CASES])
def test_a_broken_reply_is_the_episodes_error_and_the_run_goes_on(mode, words, home_action, tmp_path, short):
    out = tmp_path / "out"
    with fake(mode, home_action, tmp_path) as (_, url):
        proc, wall = run_eval(eval_cmd(url, out, short))
    records = assert_run_went_on(proc, out, 2)
    for rec in records:
        assert rec["error"] and words in rec["error"], rec["error"]
        assert "\n" not in rec["error"]
    assert "warning: 2 of 2 episodes failed" in proc.stderr
    assert wall < 120


@pytest.mark.slow
def test_slow_replies_within_the_timeout_are_waited_for(home_action, tmp_path, short):
    out = tmp_path / "out"
    with fake("slow_within_timeout", home_action, tmp_path) as (_, url):
        proc, _ = run_eval(eval_cmd(url, out, short, timeout_s=3))
    records = assert_run_went_on(proc, out, 2)
    assert all(r["error"] is None and r["policy_queries"] >= 2 for r in records)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["nan_actions", "inf_actions"])
def test_non_finite_actions_are_counted_in_the_table_and_summary(mode, home_action, tmp_path, short):
    out = tmp_path / "out"
    with fake(mode, home_action, tmp_path) as (_, url):
        proc, _ = run_eval(eval_cmd(url, out, short))
    records = assert_run_went_on(proc, out, 2)
    assert all(r["error"] is None and r["nan_actions"] > 0 for r in records)
    row = json.loads((out / "summary.json").read_text())["rows"][0]
    assert row["nan_episodes"] == 2 and row["nan_actions"] == sum(r["nan_actions"] for r in records)
    assert "warning: the policy emitted NaN actions in 2 of 2 episodes" in proc.stderr
    header, _, line = proc.stdout.splitlines()[1:4]
    # ... NaN ep, NaN act, clipped, wall s, reach cm, absent: the table shows the broken policy.
    assert "NaN ep" in header and line.split()[-6:-4] == ["2", str(row["nan_actions"])]


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["SIGKILL", "SIGSTOP"])
@pytest.mark.parametrize("workers", [1, 2])
def test_a_real_server_killed_or_frozen_mid_run(fault, workers, checkpoint, tmp_path, short):
    out = tmp_path / "out"
    with real(checkpoint, tmp_path) as (server_proc, url):
        # A 5 s client timeout: an untrained model's query takes well under it on a loaded 2-core machine.
        run = subprocess.Popen(eval_cmd(url, out, short, timeout_s=5, episodes=4, workers=workers), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 180
            while not ((out / "episodes.jsonl").exists() and read_episodes(out / "episodes.jsonl")):
                assert run.poll() is None and time.monotonic() < deadline, run.stderr.read()[-3000:]
                time.sleep(0.1)
            os.kill(server_proc.pid, getattr(signal, fault))
            t0 = time.monotonic()
            stdout, stderr = run.communicate(timeout=TIMEOUT_S)
        finally:
            run.kill()
    proc = subprocess.CompletedProcess(run.args, run.returncode, stdout, stderr)
    records = assert_run_went_on(proc, out, 4)
    assert time.monotonic() - t0 < 120
    first_done = [r for r in records if r["error"] is None]
    failed = [r for r in records if r["error"]]
    assert first_done and failed  # at least the first episode finished, at least one failed after
    for rec in failed:
        assert f"policy server {url}" in rec["error"] and HINT in rec["error"]
