"""openpi's websocket policy protocol: its numpy codec, this robot's observation keys, a client.

`python -m divla_drake.serve --protocol openpi` speaks it, so `openpi_client.WebsocketClientPolicy`
drives a divla_drake policy, and `eval --policy openpi://HOST:PORT` (`OpenPIPolicy`) evaluates a
policy that an openpi-style server (`openpi.serving.websocket_policy_server`) serves. The wire
format, as openpi's `openpi_client/msgpack_numpy.py` and `websocket_policy_server.py` define it:

* one websocket per client, no compression; binary frames, each one msgpack map;
* numpy arrays are msgpack maps with *bytes* keys ``{b"__ndarray__": True, b"data": raw bytes,
  b"dtype": dtype.str, b"shape": [...]}``, numpy scalars ``{b"__npgeneric__": True, b"data":
  item, b"dtype": dtype.str}`` (object, void and complex dtypes are refused);
* on connect the server sends its metadata map (free-form; no "type" field);
* each request is one observation map, each reply one map with ``"actions"`` (H, D) plus
  ``"server_timing": {"infer_ms", "prev_total_ms"}``; there is no reset message;
* on an error the server sends the error text as a *text* frame and closes the connection
  (code 1011).

Observation keys for this robot (the LIBERO example's naming, one image per station camera):

* ``observation/<camera>_image``: (S, S, 3) uint8, for each name in the metadata's
  "camera_names" (sorting: front, side, wrist; (3, S, S) is taken too, as openpi's transforms do);
* ``observation/state``: (D,) float, the arm's joint positions and gripper width (what the
  policy conditions on; D = 8 for the Panda);
* ``observation/joint_state``: (2D,) float, that state followed by its velocities;
* ``prompt``: the instruction (str);
* ``episode_seed`` (optional int): the server re-seeds the connection's policy when it changes,
  so a remote episode draws the same noise as an in-process one of that seed.

This module imports neither pydrake nor torch: the server imports its codec too.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from urllib.parse import parse_qs, urlsplit

import msgpack
import numpy as np

from divla_drake.systems.remote_policy import DEFAULT_TIMEOUT_S, RemotePolicy, RemotePolicyError

IMAGE_KEY = "observation/{}_image"
STATE_KEY = "observation/state"
JOINT_STATE_KEY = "observation/joint_state"
PROMPT_KEY = "prompt"
SEED_KEY = "episode_seed"
# Chunk rows played per query when neither the server's metadata nor the URL says (adapters' default).
DEFAULT_ACTION_STEPS = 8
# What openpi refuses to pack, and what no peer's bytes may become here.
_REFUSED_KINDS = ("V", "O", "c")


# -- codec ----------------------------------------------------------------------------------------
def _pack_numpy(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise ValueError(f"openpi's msgpack-numpy cannot carry dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def _unpack_numpy(obj: dict):
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in _REFUSED_KINDS:
            raise ValueError(f"received a numpy array of dtype {dtype}, which openpi's codec refuses")
        # Copied: the array would otherwise view the (read-only) message bytes.
        return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=tuple(obj[b"shape"])).copy()
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj) -> bytes:
    """Encodes as openpi's `msgpack_numpy.packb` does (bytes keys, raw array bytes)."""
    return msgpack.packb(obj, default=_pack_numpy, use_bin_type=True)


def unpackb(data: bytes):
    """Decodes what openpi's `msgpack_numpy.packb` wrote."""
    return msgpack.unpackb(data, object_hook=_unpack_numpy, raw=False)


# -- observations ---------------------------------------------------------------------------------
class ObservationError(ValueError):
    """An openpi observation that lacks a key or holds a value of the wrong kind (one line)."""


def to_openpi(obs: dict, episode_seed: int | None = None) -> dict:
    """This project's observation (`PolicySystem.observation`) as openpi observation keys."""
    message = {IMAGE_KEY.format(name): np.ascontiguousarray(img) for name, img in obs["images"].items()}
    message[STATE_KEY] = np.asarray(obs["state"], np.float64)
    state = message[STATE_KEY]
    # A still scene (the VQA probe's) comes without the joint state: the arm is at rest.
    joint_state = obs.get("joint_state")
    message[JOINT_STATE_KEY] = (np.concatenate([state, np.zeros_like(state)]) if joint_state is None
                                else np.asarray(joint_state, np.float64))
    message[PROMPT_KEY] = str(obs["instruction"])
    if episode_seed is not None:
        message[SEED_KEY] = int(episode_seed)
    return message


def observation_keys(camera_names) -> list[str]:
    """The keys an openpi client sends to a server with these cameras (episode_seed optional)."""
    return [IMAGE_KEY.format(c) for c in camera_names] + [STATE_KEY, JOINT_STATE_KEY, PROMPT_KEY]


def _image(message: dict, key: str, size: int | None) -> np.ndarray:
    img = message[key]
    if isinstance(img, dict) and "__ndarray__" in img:
        raise ObservationError(f"{key}: a numpy map with str keys; openpi's msgpack_numpy writes bytes keys "
                               f"(b'__ndarray__'): pack with openpi_client.msgpack_numpy")
    if not isinstance(img, np.ndarray):
        raise ObservationError(f"{key}: expected a numpy array, got {type(img).__name__}")
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = np.ascontiguousarray(img.transpose(1, 2, 0))  # (3, S, S): openpi's transforms take it too
    want = (size, size, 3) if size else ("S", "S", 3)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3 or (size and img.shape != want):
        raise ObservationError(f"{key}: expected a {want} uint8 image, got {img.shape} {img.dtype} "
                               f"(openpi_client.image_tools.convert_to_uint8 converts float images)")
    return img


def _vector(message: dict, key: str, size: int | None) -> np.ndarray:
    value = np.asarray(message[key])
    if value.dtype.kind not in "iuf" or value.ndim != 1 or (size is not None and value.shape != (size,)):
        raise ObservationError(f"{key}: expected a ({size if size is not None else 'D'},) float array, "
                               f"got {value.shape} {value.dtype}")
    if not np.isfinite(value).all():
        raise ObservationError(f"{key} has non-finite values: {value.tolist()}")
    return value.astype(float)


def from_openpi(message, *, camera_names, image_size: int | None = None,
                state_dim: int | None = None) -> tuple[dict, int | None]:
    """An openpi observation as this project's (images, state, joint_state, instruction), and its
    episode_seed (None when absent); `ObservationError` names the first key that is wrong."""
    if not isinstance(message, dict):
        raise ObservationError(f"expected an observation map, got a msgpack {type(message).__name__}")
    if message.get("type") in ("reset", "infer"):
        raise ObservationError("got a divla_drake protocol message; this server speaks openpi's protocol: "
                               "connect with --policy openpi://HOST:PORT, or serve without --protocol openpi")
    keys = observation_keys(camera_names)
    missing = [k for k in keys if k not in message]
    if missing:
        raise ObservationError(f"observation lacks {missing}; this server takes {keys} (and optionally "
                               f"{SEED_KEY!r}), got {sorted(map(str, message))}")
    images = {c: _image(message, IMAGE_KEY.format(c), image_size) for c in camera_names}
    state = _vector(message, STATE_KEY, state_dim)
    joint_state = _vector(message, JOINT_STATE_KEY, 2 * len(state))
    prompt = message[PROMPT_KEY]
    if not isinstance(prompt, str):
        raise ObservationError(f"{PROMPT_KEY}: expected the instruction as a str, got {type(prompt).__name__}")
    seed = message.get(SEED_KEY)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise ObservationError(f"{SEED_KEY}: expected an int, got {seed!r}")
    obs = {"images": images, "state": state, "joint_state": joint_state, "instruction": prompt}
    return obs, None if seed is None else int(seed)


# -- the client -----------------------------------------------------------------------------------
def parse_url(spec: str) -> tuple[str, float, int | None]:
    """'openpi://HOST:PORT[?timeout_s=N&n_action_steps=K]' -> (ws URL, timeout, n_action_steps)."""
    parts = urlsplit(spec)
    if parts.scheme != "openpi" or not parts.hostname:
        raise ValueError(f"policy URL {spec!r} must look like openpi://HOST:PORT")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"policy URL {spec!r} has a bad port") from None
    query = parse_qs(parts.query)
    unknown = set(query) - {"timeout_s", "n_action_steps"}
    if unknown:
        raise ValueError(f"policy URL {spec!r}: unknown option(s) {sorted(unknown)}; it takes timeout_s "
                         f"and n_action_steps")
    values = {}
    for key, kind in (("timeout_s", float), ("n_action_steps", int)):
        if key in query:
            try:
                values[key] = kind(query[key][-1])
            except ValueError:
                raise ValueError(f"policy URL {spec!r}: {key} must be a {kind.__name__}") from None
            if values[key] <= 0:
                raise ValueError(f"policy URL {spec!r}: {key} must be > 0")
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    url = f"ws://{host}" + (f":{port}" if port is not None else "")
    return url, values.get("timeout_s", DEFAULT_TIMEOUT_S), values.get("n_action_steps")


class OpenPIPolicy(RemotePolicy):
    """Client of an openpi-style policy server, with the `infer(obs)` / `reset(seed)` seam.

    openpi has no reset message, so `reset(seed)` opens a fresh connection (a server keeps policy
    state per connection) and each observation carries ``episode_seed``. A reply's "reasoning" is
    optional (a pi0 server sends none); its "actions" must be a 2-D numeric array.
    n_action_steps comes from the URL, else the metadata's, else 8.
    """

    hint = "is an openpi-style policy server (e.g. python -m divla_drake.serve --protocol openpi) running?"

    def __init__(self, url: str, *, timeout_s: float = DEFAULT_TIMEOUT_S, n_action_steps: int | None = None):
        if not str(url).startswith(("ws://", "wss://")):
            url, timeout_s, n_action_steps = parse_url(url)
        super().__init__(url, timeout_s=timeout_s)
        self._n_action_steps, self._seed = n_action_steps, None

    @classmethod
    def from_spec(cls, spec: str) -> OpenPIPolicy:
        url, timeout, steps = parse_url(spec)
        return cls(url, timeout_s=timeout, n_action_steps=steps)

    def _decode(self, data) -> dict:
        if isinstance(data, str):  # openpi's server reports a failure as a text frame, then closes
            lines = [line for line in data.strip().splitlines() if line.strip()]
            raise RemotePolicyError(f"policy server {self.url} failed the request: "
                                    f"{lines[-1].strip() if lines else 'an empty error text'}")
        try:
            message = unpackb(data)
        except Exception as e:  # noqa: BLE001 - msgpack's errors, a bad array header: the peer's fault
            raise RemotePolicyError(f"policy server {self.url} sent a frame that is not openpi msgpack-numpy "
                                    f"({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
        if not isinstance(message, dict):
            raise RemotePolicyError(f"policy server {self.url} sent a msgpack {type(message).__name__}, "
                                    f"not a map")
        return message

    def _connect(self) -> None:
        self.close()
        deadline = time.monotonic() + self.timeout_s
        ws = self._open(deadline)
        try:
            metadata = self._decode(self._recv(ws, deadline - time.monotonic()))
            if metadata.get("type") == "metadata":
                raise RemotePolicyError(f"policy server {self.url} speaks divla_drake's own protocol, not openpi's; "
                                        f"pass --policy {self.url}, or serve it with --protocol openpi")
            names, steps = metadata.get("camera_names", []), metadata.get("n_action_steps", 1)
            if not (isinstance(names, list) and all(isinstance(c, str) for c in names)):
                raise RemotePolicyError(f"policy server {self.url} sent camera_names={names!r}, not a list of names")
            if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
                raise RemotePolicyError(f"policy server {self.url} sent n_action_steps={steps!r}, "
                                        f"not a positive integer")
        except RemotePolicyError:
            ws.close()
            raise
        self._metadata, self._ws = metadata, ws

    @property
    def n_action_steps(self) -> int:
        return int(self._n_action_steps or self.metadata.get("n_action_steps", DEFAULT_ACTION_STEPS))

    @property
    def camera_names(self) -> tuple[str, ...]:
        """The server's cameras, or () when its metadata does not name them."""
        return tuple(self.metadata.get("camera_names", ()))

    def reset(self, seed: int) -> None:
        """Starts an episode: a fresh connection, and ``episode_seed`` = seed in what follows."""
        self._seed = int(seed)
        self._connect()

    def use_cameras(self, cameras) -> None:
        """openpi's protocol cannot carry a calibration: a server that triangulates with one (its
        metadata's "camera_calibration") must already use the station's cameras."""
        served = self.metadata.get("camera_calibration")
        given = [dataclasses.asdict(c) if dataclasses.is_dataclass(c) else dict(c) for c in cameras]
        if served is not None and served != given:
            raise RemotePolicyError(
                f"policy server {self.url} triangulates with its own camera calibration, which differs from "
                f"the station's ({[c['name'] for c in given]}, e.g. under --camera-shift), and openpi's protocol "
                f"cannot send it; pass --policy ws://... (divla_drake's protocol sends it), or evaluate in process")

    def infer(self, obs: dict) -> dict:
        """One query: this project's observation as openpi keys; the reply's actions and reasoning."""
        from websockets.exceptions import ConnectionClosed

        t0 = time.perf_counter()
        if self._ws is None:
            self._connect()
        try:
            self._ws.send(packb(to_openpi(obs, self._seed)))
            reply = self._decode(self._recv(self._ws, self.timeout_s))
        except ConnectionClosed as e:
            self.close()
            raise self._gone(f"closed the connection ({e})", connection_lost=True) from None
        except RemotePolicyError:
            self.close()  # a late reply would answer the next query; openpi closes after an error anyway
            raise
        actions = reply.get("actions")
        if not (isinstance(actions, np.ndarray) and actions.ndim == 2 and actions.dtype.kind in "iuf"):
            self.close()
            raise RemotePolicyError(f"policy server {self.url} sent a reply without a 2-D numeric 'actions' "
                                    f"array (got {type(actions).__name__} {getattr(actions, 'shape', '')}); "
                                    f"is it an openpi policy server?")
        self.last_round_trip_ms = 1e3 * (time.perf_counter() - t0)
        timing = reply.get("server_timing")
        self.last_server_time_ms = timing.get("infer_ms") if isinstance(timing, dict) else None
        return {**reply, "reasoning": str(reply.get("reasoning", "")), "actions": actions,
                "server_time_ms": self.last_server_time_ms}


@functools.lru_cache(maxsize=8)
def shared_client(spec: str) -> OpenPIPolicy:
    """One client per process and 'openpi://HOST:PORT[?...]', reused across episodes."""
    return OpenPIPolicy.from_spec(spec)
