"""The policy server on loopback: replies equal in-process inference; a dead server is a clear error."""

import json
import re
import select
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
import torch

from divla_drake import eval as divla_eval
from divla_drake.episode import run_episode
from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.testing import fake_obs, make_untrained_checkpoint
from divla_drake.results import read_episodes
from divla_drake.scenario import load_scenario

# Raises ImportError (so: skip) without msgpack and websockets, which the test extra installs.
remote = pytest.importorskip("divla_drake.systems.remote_policy",
                             reason="the policy server needs pip install 'divla_drake[serve]'")
serve = pytest.importorskip("divla_drake.serve")
RemotePolicy, RemotePolicyError = remote.RemotePolicy, remote.RemotePolicyError
packb, unpackb, parse_url = remote.packb, remote.unpackb, remote.parse_url

HINT = "is `python -m divla_drake.serve` running?"
# Episodes end after 0.6 + 1 + 1 s per object of simulated time: a few policy queries each.
SHORT = "sorting:\n  time_limit_base: 1.0\n  time_limit_per_object: 1.0\n"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_untrained_checkpoint(tmp_path_factory.mktemp("ckpt") / "divla_tiny_untrained")


@contextmanager
def served(checkpoint, tmp_path, *, start_timeout_s=90.0):
    """`python -m divla_drake.serve` on an ephemeral loopback port; always killed afterwards."""
    log = (tmp_path / "server.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "divla_drake.serve", "--policy", str(checkpoint),
                             "--port", "0", "--threads", str(torch.get_num_threads())],
                            stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        deadline = time.monotonic() + start_timeout_s
        url = None
        while url is None:
            left = deadline - time.monotonic()
            assert left > 0 and proc.poll() is None, f"server did not start: {(tmp_path / 'server.log').read_text()}"
            if select.select([proc.stdout], [], [], min(left, 1.0))[0]:
                match = re.search(r"ws://127\.0\.0\.1:\d+", proc.stdout.readline())
                url = match.group(0) if match else None
        yield proc, url
    finally:
        proc.kill()
        proc.wait(timeout=30)
        log.close()


def test_codec_keeps_arrays_exact():
    rng = np.random.default_rng(0)
    msg = {"img": rng.integers(0, 256, (4, 5, 3), dtype=np.uint8), "x": rng.normal(size=(3, 2)).astype(np.float32),
           "strided": np.arange(12.0).reshape(3, 4)[:, ::2], "n": np.int64(7), "s": "text", "f": 0.1}
    out = unpackb(packb(msg))
    for key in ("img", "x", "strided"):
        assert out[key].dtype == msg[key].dtype and out[key].shape == msg[key].shape
        np.testing.assert_array_equal(out[key], msg[key])
    assert out["n"] == 7 and out["s"] == "text" and out["f"] == 0.1
    with pytest.raises(TypeError, match="numeric dtypes only"):
        packb({"bad": np.array(["a"], dtype=object)})


@pytest.mark.parametrize("spec, message", [
    ("http://host:8000", "must look like ws://HOST:PORT"),
    ("ws://host:8000?timeout_s=soon", "timeout_s must be a number"),
    ("ws://host:8000?retries=3", "unknown option"),
])
def test_bad_url_is_a_clear_error(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_url(spec)


@pytest.mark.slow
def test_replies_match_in_process_inference(checkpoint):
    local = DiVLAPolicy.from_checkpoint(checkpoint)
    obs = fake_obs(local.config, seed=3)
    server = serve.PolicyServer.from_checkpoint(checkpoint, port=0)
    with server.running() as url, RemotePolicy(url, timeout_s=60) as client:
        meta = client.metadata
        assert meta["n_action_steps"] == local.n_action_steps
        assert tuple(meta["camera_names"]) == local.camera_names
        for seed in (0, 7):
            client.reset(seed)
            local.reset(seed)
            for _ in range(2):  # the second query continues the same generator on both sides
                remote, expected = client.infer(obs), local.infer(obs)
                assert remote["reasoning"] == expected["reasoning"]
                assert remote["actions"].dtype == np.float32
                np.testing.assert_array_equal(remote["actions"], expected["actions"])
                assert remote["server_time_ms"] > 0 and client.last_round_trip_ms >= remote["server_time_ms"]
        # A bad request fails that request with the server's reason; the connection stays usable.
        with pytest.raises(RemotePolicyError, match="refused the request: ValueError: observation lacks"):
            client.infer({"images": {}})
        # Each connection has its own policy state: interleaved clients do not disturb each other.
        with RemotePolicy(url, timeout_s=60) as other:
            local.reset(5)
            expected = [local.infer(obs)["actions"] for _ in range(2)]
            client.reset(5)
            other.reset(5)
            for k in range(2):
                np.testing.assert_array_equal(client.infer(obs)["actions"], expected[k])
                np.testing.assert_array_equal(other.infer(obs)["actions"], expected[k])


@pytest.mark.slow
def test_killed_server_is_a_clear_bounded_error(checkpoint, tmp_path):
    obs = fake_obs(DiVLAPolicy.from_checkpoint(checkpoint).config)
    with served(checkpoint, tmp_path) as (proc, url):
        client = RemotePolicy(url, timeout_s=2)
        client.reset(0)
        assert client.infer(obs)["actions"].shape[1] == 8
        proc.kill()
        proc.wait(timeout=30)
        t0 = time.monotonic()
        with pytest.raises(RemotePolicyError, match=re.escape(f"policy server {url} ") + ".*" + re.escape(HINT)):
            client.infer(obs)
        # The next episode's reset tries to reconnect, for timeout_s, then gives up.
        with pytest.raises(RemotePolicyError, match=re.escape(f"{url} did not answer within 2 s; {HINT}")):
            client.reset(1)
        assert time.monotonic() - t0 < 15


def test_a_connection_dropped_during_the_handshake_is_retried_then_a_clear_error(monkeypatch):
    # A server killed between its TCP accept and the handshake makes the request's send raise
    # ConnectionClosedError inside websockets' connect (seen once in CI, under load).
    from websockets.exceptions import ConnectionClosedError
    from websockets.sync import client as ws_client

    calls = []

    def dropped(*args, **kwargs):
        calls.append(args[0])
        raise ConnectionClosedError(None, None)

    monkeypatch.setattr(ws_client, "connect", dropped)
    url = "ws://127.0.0.1:9"
    with pytest.raises(RemotePolicyError, match=re.escape(f"policy server {url} did not answer within 0.5 s; {HINT}")):
        RemotePolicy(url, timeout_s=0.5).reset(0)
    assert len(calls) >= 2 and set(calls) == {url}  # retried until the deadline, not given up at once


@pytest.mark.slow
def test_eval_through_server_matches_in_process_and_survives_its_death(checkpoint, tmp_path):
    short = tmp_path / "short.yaml"
    short.write_text(SHORT)
    scenario = load_scenario("sorting", filename=short).replace(setting="seen")
    reference = run_episode(scenario, 1, str(checkpoint))
    assert reference["error"] is None and reference["policy_queries"] >= 2
    out = tmp_path / "eval"
    with served(checkpoint, tmp_path) as (proc, url):
        result = {}

        def evaluate():
            result.update(divla_eval.run("sorting", policy=f"{url}?timeout_s=3", setting="seen", episodes=3,
                                         seed=1, out=out, scenario_file=short, progress=False, quiet=True))

        thread = threading.Thread(target=evaluate, daemon=True)
        thread.start()
        deadline = time.monotonic() + 120
        while not ((out / "episodes.jsonl").exists() and read_episodes(out / "episodes.jsonl")):
            assert time.monotonic() < deadline and thread.is_alive(), "the first episode did not finish"
            time.sleep(0.05)
        proc.kill()  # mid-run: episode 2 is starting or running
        thread.join(timeout=120)
        assert not thread.is_alive(), "the evaluation did not go on after the server died"
    first, *rest = result["episodes"]

    def key(ep):
        return (ep["seed"], ep["objects"], ep["reasoning_trace"], ep["sim_time_s"], ep["policy_queries"])

    assert first["error"] is None and key(first) == key(reference)
    assert [e["seed"] for e in rest] == [2, 3]
    for ep in rest:
        assert ep["error"] and f"policy server {url}" in ep["error"] and HINT in ep["error"]
    assert result["rows"][0]["failed_episodes"] == 2
    assert len(read_episodes(out / "episodes.jsonl")) == 3
    assert json.loads((out / "summary.json").read_text())["rows"][0]["episodes"] == 3


def test_unreachable_server_at_start_is_exit_2(tmp_path, capsys):
    with socket.socket() as s:  # a port that nothing listens on once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["sorting", "--policy", f"ws://127.0.0.1:{port}?timeout_s=0.5", "--out", str(tmp_path), "--no-progress"]
    assert divla_eval.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "did not answer within 0.5 s" in err and HINT in err


def test_serve_bad_checkpoint_is_exit_2(capsys):
    assert serve.main(["--policy", "/no/such/checkpoint", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "does not exist" in err
