"""openpi's websocket policy protocol, both ways, on loopback (issue #39).

`openpi-client` (PyPI 0.1.2) pins numpy<2, which cannot live beside this project's numpy 2, so it
is no extra of this project. The openpi side of most tests is a fixture written from openpi's wire
format (packages/openpi-client/src/openpi_client/msgpack_numpy.py, websocket_client_policy.py and
src/openpi/serving/websocket_policy_server.py): its own msgpack encoding with bytes keys, not
this project's codec, so a codec that drifts from openpi's fails here. The last two run the real
package from a Python of its own, when DIVLA_OPENPI_PYTHON names one (docs/evaluation.md).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import select
import subprocess
import threading
from contextlib import contextmanager

import msgpack
import numpy as np
import pytest

remote = pytest.importorskip("divla_drake.systems.remote_policy",
                             reason="the policy server needs pip install 'divla_drake[serve]'")
from divla_drake import serve  # noqa: E402
from divla_drake.systems import openpi_protocol as openpi  # noqa: E402

CAMERAS = ["front", "side", "wrist"]
SIZE = 16


# -- the openpi side, from its documented wire format ----------------------------------------------
def fixture_pack(obj) -> bytes:
    """openpi_client.msgpack_numpy.packb: arrays as maps with bytes keys."""
    def default(o):
        if isinstance(o, np.ndarray):
            return {b"__ndarray__": True, b"data": o.tobytes(), b"dtype": o.dtype.str, b"shape": o.shape}
        if isinstance(o, np.generic):
            return {b"__npgeneric__": True, b"data": o.item(), b"dtype": o.dtype.str}
        return o
    return msgpack.packb(obj, default=default)


def fixture_unpack(data: bytes):
    def hook(o):
        if b"__ndarray__" in o:
            return np.ndarray(buffer=o[b"data"], dtype=np.dtype(o[b"dtype"]), shape=o[b"shape"])
        if b"__npgeneric__" in o:
            return np.dtype(o[b"dtype"]).type(o[b"data"])
        return o
    return msgpack.unpackb(data, object_hook=hook)


class FixtureClient:
    """openpi_client.WebsocketClientPolicy: metadata on connect; infer sends one map; a text reply
    is the server's error."""

    def __init__(self, url: str):
        from websockets.sync.client import connect

        self.ws = connect(url, compression=None, max_size=None, proxy=None, open_timeout=10, legacy=True)
        self.metadata = fixture_unpack(self.ws.recv(timeout=10))

    def infer(self, obs: dict) -> dict:
        self.ws.send(fixture_pack(obs))
        reply = self.ws.recv(timeout=30)
        if isinstance(reply, str):
            raise RuntimeError(f"Error in inference server:\n{reply}")
        return fixture_unpack(reply)

    def close(self):
        self.ws.close()


def fixture_actions(obs: dict) -> np.ndarray:
    """What the fixture server's policy answers: a function of every key it is sent."""
    images = sum(float(obs[f"observation/{c}_image"].mean()) for c in CAMERAS)
    return np.tile(obs["observation/state"] + images / 1e3, (10, 1)).astype(np.float32)


@contextmanager
def fixture_server(metadata: dict):
    """openpi's WebsocketPolicyServer: metadata, then observation -> {"actions", "server_timing"};
    on an error the text frame, then close 1011. A prompt "fail" raises inside its policy."""
    from websockets.asyncio.server import serve as ws_serve

    async def handler(ws):
        await ws.send(fixture_pack(metadata))
        async for data in ws:
            obs = fixture_unpack(data)
            if obs.get("prompt") == "fail":
                await ws.send("Traceback (most recent call last):\n  ...\nValueError: boom\n")
                await ws.close(1011, "Internal server error. Traceback included in previous frame.")
                return
            await ws.send(fixture_pack({"actions": fixture_actions(obs), "server_timing": {"infer_ms": 1.5}}))

    ready, box = threading.Event(), {}

    async def main():
        box["stop"] = asyncio.get_running_loop().create_future()
        async with ws_serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
            box["port"] = server.sockets[0].getsockname()[1]
            box["loop"] = asyncio.get_running_loop()
            ready.set()
            await box["stop"]

    thread = threading.Thread(target=asyncio.run, args=(main(),), daemon=True)
    thread.start()
    assert ready.wait(10)
    try:
        yield f"127.0.0.1:{box['port']}"
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set_result, None)
        thread.join(timeout=10)


# -- a policy to serve: cheap and deterministic in its seed ----------------------------------------
class SeededPolicy:
    def __init__(self):
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def infer(self, obs: dict) -> dict:
        views = np.stack([obs["images"][c] for c in CAMERAS]).astype(np.float32)
        noise = self.rng.normal(size=(4, 8)).astype(np.float32)
        actions = noise + np.asarray(obs["state"], np.float32) + views.mean() / 255
        velocity = float(np.abs(obs["joint_state"][8:]).sum())
        return {"reasoning": f"{obs['instruction']} {velocity:.3f}", "actions": actions, "nan_count": 0}


META = {"camera_names": CAMERAS, "image_size": SIZE, "n_action_steps": 3, "state_dim": 8}


def observation(seed: int) -> dict:
    """This project's observation, as PolicySystem.observation builds it."""
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMERAS},
            "state": rng.uniform(-1, 1, 8), "joint_state": rng.uniform(-1, 1, 16),
            "instruction": "sort the objects", "time": 0.1 * seed}


@contextmanager
def served(protocol: str):
    server = serve.PolicyServer(SeededPolicy, META, port=0, protocol=protocol)
    with server.running() as url:
        yield url


# -- tests -----------------------------------------------------------------------------------------
def test_codec_writes_openpi_maps_with_bytes_keys():
    image = np.arange(SIZE * SIZE * 3, dtype=np.uint8).reshape(SIZE, SIZE, 3)
    state = np.linspace(-1, 1, 8, dtype=np.float32)
    raw = msgpack.unpackb(openpi.packb({"img": image, "state": state, "n": np.int64(3)}))
    assert raw["img"] == {b"__ndarray__": True, b"data": image.tobytes(), b"dtype": "|u1", b"shape": [SIZE, SIZE, 3]}
    assert raw["state"][b"dtype"] == "<f4" and raw["state"][b"data"] == state.tobytes()
    assert raw["n"] == {b"__npgeneric__": True, b"data": 3, b"dtype": "<i8"}
    # And what openpi's encoder writes decodes to the same arrays, dtypes and shapes.
    out = openpi.unpackb(fixture_pack({"img": image, "state": state, "x": np.float32(0.5), "s": "text"}))
    assert out["img"].dtype == np.uint8 and out["img"].shape == image.shape and out["img"].flags.writeable
    np.testing.assert_array_equal(out["img"], image)
    assert out["state"].dtype == np.float32
    np.testing.assert_array_equal(out["state"], state)
    assert out["x"] == 0.5 and isinstance(out["x"], np.float32) and out["s"] == "text"
    with pytest.raises(ValueError, match="cannot carry dtype object"):
        openpi.packb({"bad": np.array([None], dtype=object)})
    with pytest.raises(ValueError, match="dtype object"):
        openpi.unpackb(msgpack.packb({"a": {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}}))


def test_observation_keys_are_validated_with_the_key_and_the_fix():
    message = openpi.to_openpi(observation(0), episode_seed=4)
    assert sorted(message) == sorted(openpi.observation_keys(CAMERAS) + ["episode_seed"])
    obs, seed = openpi.from_openpi(message, camera_names=CAMERAS, image_size=SIZE, state_dim=8)
    assert seed == 4 and obs["instruction"] == "sort the objects"
    np.testing.assert_array_equal(obs["images"]["wrist"], observation(0)["images"]["wrist"])
    chw = {**message, "observation/front_image": message["observation/front_image"].transpose(2, 0, 1)}
    np.testing.assert_array_equal(openpi.from_openpi(chw, camera_names=CAMERAS)[0]["images"]["front"],
                                  message["observation/front_image"])

    def error(**changes):
        with pytest.raises(openpi.ObservationError) as e:
            openpi.from_openpi({**message, **changes}, camera_names=CAMERAS, image_size=SIZE, state_dim=8)
        return str(e.value)

    missing = {k: v for k, v in message.items() if k != "observation/side_image"}
    with pytest.raises(openpi.ObservationError, match=r"lacks \['observation/side_image'\]"):
        openpi.from_openpi(missing, camera_names=CAMERAS)
    assert "expected a (16, 16, 3) uint8 image, got (16, 16, 3) float32" in error(
        **{"observation/wrist_image": np.zeros((SIZE, SIZE, 3), np.float32)})
    assert "convert_to_uint8" in error(**{"observation/wrist_image": np.zeros((SIZE, SIZE, 3), np.float32)})
    assert "bytes keys" in error(**{"observation/front_image": {"__ndarray__": True}})
    assert "observation/state: expected a (8,) float array, got (7,)" in error(**{"observation/state": np.zeros(7)})
    assert "observation/joint_state: expected a (16,)" in error(**{"observation/joint_state": np.zeros(8)})
    assert "non-finite" in error(**{"observation/state": np.full(8, np.nan)})
    assert "prompt: expected the instruction as a str" in error(prompt=3)
    assert "episode_seed: expected an int" in error(episode_seed="one")
    assert "divla_drake protocol message" in error(type="infer")


def test_openpi_client_fixture_drives_serve_protocol_openpi():
    with served("openpi") as url:
        client = FixtureClient(url)
        assert client.metadata["camera_names"] == CAMERAS and client.metadata["n_action_steps"] == 3
        assert client.metadata["observation_keys"] == openpi.observation_keys(CAMERAS)
        import urllib.request

        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback, never a proxy
        assert opener.open(f"http://{url[len('ws://'):]}/healthz", timeout=10).read() == b"OK\n"
        local = SeededPolicy()
        local.reset(7)
        for k in range(3):
            obs = observation(k)
            reply = client.infer(openpi.to_openpi(obs, episode_seed=7))
            expected = local.infer(obs)
            assert reply["actions"].dtype == np.float32
            np.testing.assert_array_equal(reply["actions"], expected["actions"])
            assert reply["reasoning"] == expected["reasoning"]
            assert reply["server_timing"]["infer_ms"] >= 0
            assert ("prev_total_ms" in reply["server_timing"]) == (k > 0)
        # A bad observation: openpi's server sends the error as a text frame and closes (1011).
        with pytest.raises(RuntimeError, match=r"ObservationError: observation lacks \['observation/front_image'"):
            client.infer({"prompt": "no images"})
        from websockets.exceptions import ConnectionClosed

        with pytest.raises(ConnectionClosed) as closed:
            client.ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1011
        # This project's own protocol on that server: a clear word, not a crash.
        with pytest.raises(remote.RemotePolicyError, match="speaks openpi's policy protocol, not divla_drake's; "
                                                           r"pass --policy openpi://127\.0\.0\.1:\d+ instead"):
            remote.RemotePolicy(url, timeout_s=5).reset(0)


def test_openpi_url_client_matches_in_process_inference_on_serve():
    with served("openpi") as url:
        client = openpi.OpenPIPolicy.from_spec(f"openpi://{url[len('ws://'):]}?timeout_s=10")
        assert client.n_action_steps == 3 and client.camera_names == tuple(CAMERAS)
        local = SeededPolicy()
        for seed in (0, 5, 0):  # the same seed again on a fresh connection draws the same noise
            client.reset(seed)
            local.reset(seed)
            for k in range(2):
                obs = observation(seed + k)
                got, expected = client.infer(obs), local.infer(obs)
                np.testing.assert_array_equal(got["actions"], expected["actions"])
                assert got["reasoning"] == expected["reasoning"] and got["server_time_ms"] >= 0
        still = {k: v for k, v in observation(1).items() if k != "joint_state"}  # the VQA probe's still scene
        assert client.infer(still)["reasoning"].endswith(" 0.000")
        client.close()


def test_openpi_url_client_against_an_openpi_style_server():
    with fixture_server({"policy": "pi0-like"}) as address:
        client = openpi.OpenPIPolicy.from_spec(f"openpi://{address}?timeout_s=10&n_action_steps=5")
        assert client.n_action_steps == 5 and client.camera_names == ()
        client.reset(3)
        obs = observation(2)
        reply = client.infer(obs)
        np.testing.assert_array_equal(reply["actions"], fixture_actions(openpi.to_openpi(obs)))
        assert reply["reasoning"] == "" and reply["server_time_ms"] == 1.5
        with pytest.raises(remote.RemotePolicyError, match=r"failed the request: ValueError: boom"):
            client.infer({**obs, "instruction": "fail"})
        client.reset(4)  # the server closed after its error; the next episode connects again
        assert client.infer(obs)["actions"].shape == (10, 8)
        client.close()
    with fixture_server({}) as address:
        assert openpi.OpenPIPolicy.from_spec(f"openpi://{address}").n_action_steps == openpi.DEFAULT_ACTION_STEPS


def test_wrong_protocol_is_a_clear_error_both_ways():
    with served("divla_drake") as url:
        address = url[len("ws://"):]
        with pytest.raises(remote.RemotePolicyError, match="speaks divla_drake's own protocol, not openpi's; "
                                                           f"pass --policy {url}, or serve it with --protocol openpi"):
            openpi.OpenPIPolicy.from_spec(f"openpi://{address}?timeout_s=5").reset(0)
        client = FixtureClient(url)  # an openpi client gets the metadata, then a text frame saying why
        with pytest.raises(RuntimeError, match="needs python -m divla_drake.serve --protocol openpi"):
            client.infer(openpi.to_openpi(observation(0)))
        client.close()


@pytest.mark.parametrize("spec, words", [
    ("http://h:1", "must look like openpi://HOST:PORT"),
    ("openpi://h:1?timeout_s=soon", "timeout_s must be a float"),
    ("openpi://h:1?n_action_steps=0", "n_action_steps must be > 0"),
    ("openpi://h:1?seed=3", "unknown option"),
])
def test_bad_openpi_url_is_a_clear_error(spec, words):
    with pytest.raises(ValueError, match=words):
        openpi.parse_url(spec)


@pytest.mark.parametrize("spec, words", [
    ("expert", "reads the simulator's true state"),
    ("openpi://127.0.0.1:1", "is a policy server already"),
])
def test_serve_refuses_what_no_observation_can_drive(spec, words, capsys):
    assert serve.main(["--policy", spec, "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err


class TriangulatingPolicy(SeededPolicy):
    """A policy that, like the localizer pipeline, triangulates with the station's cameras."""

    made: list = []

    def __init__(self):
        super().__init__()
        self.cameras = None
        TriangulatingPolicy.made.append(self)

    def use_cameras(self, cameras) -> None:
        self.cameras = list(cameras)


def test_the_station_calibration_reaches_a_triangulating_policy_or_is_checked():
    from divla_drake.scenario import load_scenario

    scenario = load_scenario("sorting")
    trained = [dataclasses.asdict(c) for c in scenario.cameras]
    shifted = scenario.with_camera_shift().cameras
    assert shifted != scenario.cameras
    TriangulatingPolicy.made.clear()
    server = serve.PolicyServer(TriangulatingPolicy, {**META, "camera_calibration": trained}, port=0)
    with server.running() as url, remote.RemotePolicy(url, timeout_s=10) as client:
        client.reset(0)
        client.use_cameras(shifted)  # as divla_drake.episode does after each reset
        assert TriangulatingPolicy.made[-1].cameras == list(shifted)
    # openpi's protocol cannot carry it: the client refuses a station whose cameras differ.
    server = serve.PolicyServer(TriangulatingPolicy, {**META, "camera_calibration": trained}, port=0,
                                protocol="openpi")
    with server.running() as url:
        client = openpi.OpenPIPolicy.from_spec(f"openpi://{url[len('ws://'):]}?timeout_s=10")
        client.use_cameras(scenario.cameras)  # the calibration it serves with: fine
        with pytest.raises(remote.RemotePolicyError, match="cannot send it; pass --policy ws://"):
            client.use_cameras(shifted)
        client.close()


def render_views(scenario, seed: int) -> dict:
    """The scenario's camera images of a sorting layout, the robot at home, no simulation."""
    from divla_drake.station import make_station
    from divla_drake.tasks import get_task

    station = make_station(scenario, get_task("sorting").sample_layout(scenario, seed), "expert")
    context = station.diagram.CreateDefaultContext()
    station.initialize(context)
    return {c.name: np.array(station.diagram.GetOutputPort(f"{c.name}_image").Eval(context).data)[..., :3]
            for c in scenario.cameras}


@pytest.mark.slow
def test_a_localizer_pipeline_is_served_with_the_station_calibration():
    from divla_drake.policies.resolve import resolve_policy
    from divla_drake.scenario import load_scenario
    from divla_drake.station import home_action

    pipeline = "divla_drake/checkpoints/localizer_slot_policy"
    scenario = load_scenario("sorting").replace(setting="seen")
    shifted = scenario.with_camera_shift()
    make_policy, metadata = serve.servable(pipeline)
    assert metadata["camera_calibration"] == [dataclasses.asdict(c) for c in scenario.cameras]
    # The same pair named as eval names it, CKPT?localizer=LOC, is served the same way.
    spec = f"{pipeline}/policy?localizer={pipeline}/localizer"
    assert serve.servable(spec)[1] == {**metadata, "checkpoint": spec}
    served_policies = []
    server = serve.PolicyServer(lambda: served_policies.append(make_policy()) or served_policies[-1], metadata,
                                port=0)
    q = home_action()
    obs = {"images": render_views(shifted, 1), "state": q, "joint_state": np.r_[q, np.zeros_like(q)],
           "instruction": "sort the objects"}
    local, wrong = resolve_policy(pipeline).fork(), resolve_policy(pipeline).fork()
    local.use_cameras(shifted.cameras)  # the views' own calibration; `wrong` keeps the trained one
    with server.running() as url, remote.RemotePolicy(url, timeout_s=60) as client:
        client.reset(3)
        client.use_cameras(shifted.cameras)
        for policy in (local, wrong):
            policy.reset(3)
        for _ in range(2):
            got, expected = client.infer(obs), local.infer(obs)
            wrong.infer(obs)
            np.testing.assert_array_equal(got["actions"], expected["actions"])
            assert got["reasoning"] == expected["reasoning"]
            seen = served_policies[-1].last_poses
            assert seen and sorted(seen) == sorted(local.last_poses)
            for name, X in seen.items():
                np.testing.assert_array_equal(X, local.last_poses[name])
                # Without the station's calibration the same views triangulate elsewhere.
                assert np.linalg.norm(X[:3, 3] - wrong.last_poses[name][:3, 3]) > 0.05
        small = [dataclasses.replace(c, width=64, height=64) for c in scenario.cameras]
        with pytest.raises(remote.RemotePolicyError, match="refused the request: .*the localizer was trained at 224x224"):
            client.use_cameras(small)


@pytest.mark.slow
def test_an_episode_through_openpi_equals_the_in_process_one(tmp_path):
    from divla_drake.episode import run_episode
    from divla_drake.models.divla.testing import make_untrained_checkpoint
    from divla_drake.scenario import load_scenario

    checkpoint = make_untrained_checkpoint(tmp_path / "ckpt")
    short = tmp_path / "short.yaml"
    short.write_text("sorting:\n  time_limit_base: 1.0\n  time_limit_per_object: 1.0\n")
    scenario = load_scenario("sorting", filename=short).replace(setting="seen")
    reference = run_episode(scenario, 1, str(checkpoint))
    assert reference["error"] is None and reference["policy_queries"] >= 2
    server = serve.PolicyServer.from_spec(checkpoint, port=0, protocol="openpi")
    with server.running() as url:
        got = run_episode(scenario, 1, f"openpi://{url[len('ws://'):]}?timeout_s=60")

    def key(ep):
        return (ep["seed"], ep["objects"], ep["reasoning_trace"], ep["sim_time_s"], ep["policy_queries"])

    assert got["error"] is None and key(got) == key(reference)


# -- the real openpi-client, from a Python of its own (it pins numpy<2) -----------------------------
OPENPI_PYTHON = os.environ.get("DIVLA_OPENPI_PYTHON")
needs_openpi_client = pytest.mark.skipif(
    not OPENPI_PYTHON, reason="set DIVLA_OPENPI_PYTHON to a Python with openpi-client installed: it pins "
                              "numpy<2, so it needs a venv of its own (docs/evaluation.md)")
# The client side: openpi_client.WebsocketClientPolicy on the observations in argv[2].
REAL_CLIENT = r"""
import json, sys
import numpy as np
from openpi_client import websocket_client_policy
url, obs_file, out = sys.argv[1:4]
stored = np.load(obs_file)
policy = websocket_client_policy.WebsocketClientPolicy(host=url)
result = {"metadata": policy.get_server_metadata(), "replies": []}
for k in range(int(stored["n"])):
    obs = {key.split("|")[1]: stored[key] for key in stored.files if key.startswith(f"{k}|")}
    obs["prompt"], obs["episode_seed"] = "sort the objects", 7
    reply = policy.infer(obs)
    result["replies"].append({"actions": reply["actions"].tolist(), "dtype": reply["actions"].dtype.str,
                              "reasoning": reply["reasoning"], "infer_ms": reply["server_timing"]["infer_ms"]})
try:
    policy.infer({"prompt": "no images"})
except RuntimeError as e:
    result["error"] = str(e)
json.dump(result, open(out, "w"))
"""
# The server side: openpi's WebsocketPolicyServer loop over openpi_client.msgpack_numpy.
REAL_CODEC_SERVER = r"""
import asyncio, sys
import numpy as np
from openpi_client import msgpack_numpy
from websockets.asyncio.server import serve

async def handler(ws):
    await ws.send(msgpack_numpy.packb({"camera_names": ["front", "side", "wrist"], "n_action_steps": 4}))
    async for data in ws:
        obs = msgpack_numpy.unpackb(data)
        if obs["prompt"] == "fail":
            await ws.send("Traceback (most recent call last):\nValueError: boom")
            await ws.close(1011, "Internal server error. Traceback included in previous frame.")
            return
        images = sum(float(obs[f"observation/{c}_image"].mean()) for c in ("front", "side", "wrist"))
        actions = np.tile(obs["observation/state"] + images / 1e3, (10, 1)).astype(np.float32)
        await ws.send(msgpack_numpy.packb({"actions": actions, "server_timing": {"infer_ms": 1.0}}))

async def main():
    async with serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
        print(server.sockets[0].getsockname()[1], flush=True)
        await asyncio.sleep(120)

asyncio.run(main())
"""


def _no_proxy_env() -> dict:
    env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}
    return {**env, "PYTHONNOUSERSITE": "1"}


@needs_openpi_client
def test_the_real_openpi_client_drives_serve_protocol_openpi(tmp_path):
    observations = [openpi.to_openpi(observation(k)) for k in range(3)]
    np.savez(tmp_path / "obs.npz", n=len(observations),
             **{f"{k}|{key}": v for k, obs in enumerate(observations) for key, v in obs.items() if key != "prompt"})
    (tmp_path / "client.py").write_text(REAL_CLIENT)
    with served("openpi") as url:
        subprocess.run([OPENPI_PYTHON, str(tmp_path / "client.py"), url, str(tmp_path / "obs.npz"),
                        str(tmp_path / "out.json")], check=True, timeout=60, env=_no_proxy_env())
    result = json.loads((tmp_path / "out.json").read_text())
    assert result["metadata"]["camera_names"] == CAMERAS and result["metadata"]["n_action_steps"] == 3
    local = SeededPolicy()
    local.reset(7)
    for k, reply in enumerate(result["replies"]):
        expected = local.infer({**observation(k), "instruction": "sort the objects"})
        assert reply["dtype"] == "<f4" and reply["reasoning"] == expected["reasoning"]
        np.testing.assert_array_equal(np.asarray(reply["actions"], np.float32), expected["actions"])
    assert "Error in inference server" in result["error"] and "observation lacks" in result["error"]


@needs_openpi_client
def test_openpi_url_client_against_a_server_on_openpi_clients_codec(tmp_path):
    (tmp_path / "server.py").write_text(REAL_CODEC_SERVER)
    proc = subprocess.Popen([OPENPI_PYTHON, str(tmp_path / "server.py")], stdout=subprocess.PIPE, text=True,
                            env=_no_proxy_env())
    try:
        assert select.select([proc.stdout], [], [], 30)[0], "the openpi-codec server did not start"
        port = int(proc.stdout.readline())
        client = openpi.OpenPIPolicy.from_spec(f"openpi://127.0.0.1:{port}?timeout_s=20")
        assert client.n_action_steps == 4 and client.camera_names == tuple(CAMERAS)
        client.reset(0)
        for k in range(2):
            obs = observation(k)
            reply = client.infer(obs)
            assert reply["actions"].dtype == np.float32 and reply["reasoning"] == ""
            np.testing.assert_array_equal(reply["actions"], fixture_actions(openpi.to_openpi(obs)))
        with pytest.raises(remote.RemotePolicyError, match="failed the request: ValueError: boom"):
            client.infer({**observation(0), "instruction": "fail"})
        client.close()
    finally:
        proc.kill()
        proc.wait(timeout=10)
