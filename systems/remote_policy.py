"""A policy on another machine: `RemotePolicy(url)` speaks to `python -m divla_drake.serve`.

`RemotePolicy` has the same `infer(obs)` / `reset(seed)` seam as `DiVLAPolicy`, so `PolicySystem`
drives it unchanged. The API is synchronous on purpose: the Drake periodic update that calls
`infer` must have the chunk before the simulation goes on.

Wire protocol (one websocket per client; msgpack frames, numpy arrays as ext type 1):

* on connect the server sends ``{"type": "metadata", "camera_names", "image_size",
  "n_action_steps", "action_dim", "state_dim", "horizon", "checkpoint"}``;
* ``{"type": "reset", "seed": int}`` -> ``{"type": "reset", "seed": int}``;
* ``{"type": "cameras", "cameras": [CameraSpec fields]}`` -> ``{"type": "cameras", "used": bool}``:
  the station's calibration, sent only to a server whose metadata has "camera_calibration"
  (a localizer pipeline triangulates with it);
* ``{"type": "infer", "obs": {...}}`` -> ``{"type": "infer", "reasoning", "actions",
  "nan_count", "reasoning_regenerated", "query_index", "server_time_ms"}``;
* a request the server cannot serve -> ``{"type": "error", "error": "one line"}``.

Whatever the peer does, a call ends within ``timeout_s`` (per connection attempt and per reply)
with a one-line `RemotePolicyError`: refused or dropped connections, a server that is frozen
(SIGSTOP) or slow, replies that are not msgpack maps, of the wrong type, or without the fields
the protocol names.

The server keeps one policy state (generator, reasoning cache) per connection, so several
clients never share an episode's randomness.

This module imports neither pydrake nor torch: the server imports its codec too.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from typing import Any
from urllib.parse import parse_qs, urlsplit, urlunsplit

import numpy as np

try:
    import msgpack
    import websockets  # noqa: F401 - imported lazily below; checked here for the clear message
except ImportError as e:
    raise ImportError(f"the policy server and its client need msgpack and websockets ({e}); install "
                      f"them with pip install 'divla_drake[serve]'") from None

# msgpack ext type of a numpy array: payload msgpack([dtype.str, shape, raw bytes]).
NDARRAY_EXT = 1
# Three 224 px RGB views are ~450 KiB; the websockets default cap is 1 MiB.
MAX_MESSAGE_BYTES = 64 * 2**20
DEFAULT_TIMEOUT_S = 30.0
# websockets' own log: its I/O thread logs a peer's protocol garbage with a traceback ("unexpected
# internal error") that the RemotePolicyError raised here already reports in one line.
_WS_LOG = logging.getLogger(__name__ + ".websockets")
_WS_LOG.addHandler(logging.NullHandler())
_WS_LOG.propagate = False
# What a server must send: on connect, and in each infer reply.
METADATA_FIELDS = ("camera_names", "n_action_steps")
INFER_FIELDS = ("actions", "reasoning")


class RemotePolicyError(RuntimeError):
    """The policy server is unreachable, went away, or refused a request (one-line message).

    Attributes:
        connection_lost: an open connection closed under the request (the server died or
            restarted), as opposed to a timeout or a refused request.
    """

    def __init__(self, message: str, *, connection_lost: bool = False):
        super().__init__(message)
        self.connection_lost = connection_lost


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biufc":
            raise TypeError(f"cannot send a numpy array of dtype {obj.dtype} (numeric dtypes only)")
        arr = np.ascontiguousarray(obj)
        return msgpack.ExtType(NDARRAY_EXT, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()]))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def _ext_hook(code: int, data: bytes):
    if code != NDARRAY_EXT:
        return msgpack.ExtType(code, data)
    dtype, shape, raw = msgpack.unpackb(data)
    dtype = np.dtype(dtype)
    if dtype.kind not in "biufc":  # never build object arrays from a peer's bytes
        raise TypeError(f"received a numpy array of dtype {dtype} (numeric dtypes only)")
    # Copy: frombuffer views the (read-only) message bytes.
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def packb(message: dict) -> bytes:
    """Encodes a message; numpy arrays keep dtype, shape and bytes exactly."""
    return msgpack.packb(message, default=_default, use_bin_type=True)


def unpackb(data: bytes) -> dict:
    """Decodes a message written by `packb`."""
    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False)


def parse_url(spec: str) -> tuple[str, float]:
    """Splits 'ws://HOST:PORT[?timeout_s=N]' into the websocket URL and the client timeout."""
    parts = urlsplit(spec)
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise ValueError(f"policy URL {spec!r} must look like ws://HOST:PORT")
    try:
        _ = parts.port
    except ValueError:
        raise ValueError(f"policy URL {spec!r} has a bad port") from None
    query = parse_qs(parts.query)
    unknown = set(query) - {"timeout_s"}
    if unknown:
        raise ValueError(f"policy URL {spec!r}: unknown option(s) {sorted(unknown)}; only timeout_s")
    timeout = DEFAULT_TIMEOUT_S
    if "timeout_s" in query:
        try:
            timeout = float(query["timeout_s"][-1])
        except ValueError:
            raise ValueError(f"policy URL {spec!r}: timeout_s must be a number") from None
        if timeout <= 0:
            raise ValueError(f"policy URL {spec!r}: timeout_s must be > 0")
    return urlunsplit((parts.scheme, parts.netloc, parts.path, "", "")), timeout


class RemotePolicy:
    """Client of a policy server, with the `infer(obs)` / `reset(seed)` seam of `DiVLAPolicy`.

    It connects lazily (and reconnects at `reset`, the start of an episode), so a server that
    restarted between episodes is picked up again. A connection lost in the middle of an episode
    is an error, not a silent reconnect: the server's fresh policy state would not continue the
    episode's random stream.

    Attributes:
        url: the server's websocket URL.
        timeout_s: how long to wait for a connection or for any one reply.
        last_server_time_ms: the server's inference time of the last `infer`.
        last_round_trip_ms: wall time of the last `infer`, as seen here.
    """

    def __init__(self, url: str, *, timeout_s: float = DEFAULT_TIMEOUT_S):
        url, _ = parse_url(url)
        if timeout_s <= 0:
            raise ValueError(f"{timeout_s=} must be > 0")
        self.url = url
        self.timeout_s = float(timeout_s)
        self._ws = None
        self._metadata: dict | None = None
        self.last_server_time_ms: float | None = None
        self.last_round_trip_ms: float | None = None

    @classmethod
    def from_spec(cls, spec: str) -> RemotePolicy:
        """Builds a client from 'ws://HOST:PORT[?timeout_s=N]'."""
        url, timeout = parse_url(spec)
        return cls(url, timeout_s=timeout)

    # -- connection -------------------------------------------------------------------------------
    # What the one-line errors of a lost or silent server ask.
    hint = "is `python -m divla_drake.serve` running?"

    def _gone(self, what: str, *, connection_lost: bool = False) -> RemotePolicyError:
        return RemotePolicyError(f"policy server {self.url} {what}; {self.hint}", connection_lost=connection_lost)

    def _open(self, deadline: float):
        """A websocket to the server, retried until ``deadline`` (time.monotonic())."""
        from websockets.exceptions import InvalidURI
        from websockets.sync.client import connect

        while True:
            try:
                # proxy=None: a loopback or cluster server must not go through $HTTP_PROXY.
                # legacy=True: a plain connection that lives across calls (closed by close()),
                # not the context-manager form. No compression: images barely shrink.
                ws = connect(self.url, open_timeout=max(deadline - time.monotonic(), 0.05),
                             compression=None, proxy=None, max_size=MAX_MESSAGE_BYTES,
                             close_timeout=1.0, legacy=True, logger=_WS_LOG)
                break
            except InvalidURI as e:
                raise RemotePolicyError(f"policy URL {self.url!r} is not a websocket URL ({e})") from None
            except Exception:  # noqa: BLE001 - OSError, TimeoutError, InvalidHandshake, ConnectionClosed, ...
                # The server may still be starting (loading its checkpoint), or be dying between its
                # TCP accept and the handshake (sending the request then raises ConnectionClosed):
                # retry until the deadline. Any exception: a peer that answers the handshake with
                # garbage can trip an assertion inside websockets (17.4).
                if time.monotonic() + 0.2 >= deadline:
                    raise self._gone(f"did not answer within {self.timeout_s:g} s") from None
                time.sleep(0.2)
        return ws

    def _connect(self) -> None:
        self.close()
        deadline = time.monotonic() + self.timeout_s
        ws = self._open(deadline)
        try:
            metadata = self._expect(ws, "metadata", deadline - time.monotonic())
        except RemotePolicyError:
            ws.close()
            raise
        metadata.pop("type")
        try:
            self._check_fields(metadata, METADATA_FIELDS, "metadata")
            names = metadata["camera_names"]
            if not (isinstance(names, list) and all(isinstance(c, str) for c in names)):
                raise RemotePolicyError(f"policy server {self.url} sent camera_names="
                                        f"{metadata['camera_names']!r}, not a list of names")
            if not (isinstance(metadata["n_action_steps"], int) and metadata["n_action_steps"] >= 1):
                raise RemotePolicyError(f"policy server {self.url} sent n_action_steps="
                                        f"{metadata['n_action_steps']!r}, not a positive integer")
        except RemotePolicyError:
            ws.close()
            raise
        self._metadata, self._ws = metadata, ws

    def _check_fields(self, message: dict, fields, what: str) -> None:
        missing = [k for k in fields if k not in message]
        if missing:
            raise RemotePolicyError(f"policy server {self.url} sent {what} without {', '.join(missing)}; "
                                    f"is it a divla_drake.serve server of this version?")

    def _decode(self, data) -> dict:
        """One received frame as a message (a msgpack map), or a RemotePolicyError saying what it was."""
        if not isinstance(data, bytes):
            raise RemotePolicyError(f"policy server {self.url} sent a text frame, not a msgpack message; "
                                    f"is it a divla_drake.serve server?")
        try:
            message = unpackb(data)
        except Exception as e:  # noqa: BLE001 - msgpack's errors, a bad array header: the peer's fault
            text = " ".join(str(e).split())[:120]
            raise RemotePolicyError(f"policy server {self.url} sent a reply that is not a msgpack message "
                                    f"({type(e).__name__}: {text}); is it a divla_drake.serve server?") from None
        if not isinstance(message, dict):
            raise RemotePolicyError(f"policy server {self.url} sent a msgpack {type(message).__name__}, not a "
                                    f"message (a map); is it a divla_drake.serve server?")
        return message

    def _recv(self, ws, timeout: float):
        """One frame from the server, within ``timeout`` s, or a RemotePolicyError saying what happened."""
        from websockets.exceptions import ConnectionClosed

        try:
            return ws.recv(timeout=max(timeout, 0.01))
        except TimeoutError:
            raise self._gone(f"did not answer within {self.timeout_s:g} s") from None
        except ConnectionClosed as e:
            raise self._gone(f"closed the connection ({e})", connection_lost=True) from None
        except Exception as e:  # noqa: BLE001 - websockets' internals on a peer's garbage: the peer's fault
            raise self._gone(f"broke the connection ({type(e).__name__}: {' '.join(str(e).split())[:120]})",
                             connection_lost=True) from None

    def _expect(self, ws, kind: str, timeout: float) -> dict:
        """Receives one message of type `kind` (an "error" reply raises with the server's words)."""
        message = self._decode(self._recv(ws, timeout))
        if message.get("type") == "error":
            raise RemotePolicyError(f"policy server {self.url} refused the request: {message.get('error')}")
        if kind == "metadata" and "type" not in message:
            # openpi's WebsocketPolicyServer sends its bare metadata map on connect.
            raise RemotePolicyError(f"policy server {self.url} sent metadata without a type: it speaks openpi's "
                                    f"policy protocol, not divla_drake's; pass --policy "
                                    f"openpi://{self.url.split('://', 1)[1]} instead")
        if message.get("type") != kind:
            raise RemotePolicyError(f"policy server {self.url} sent a {message.get('type')!r} message, "
                                    f"expected {kind!r}; is it a divla_drake.serve server?")
        return message

    def _request(self, message: dict, kind: str) -> dict:
        from websockets.exceptions import ConnectionClosed

        if self._ws is None:
            self._connect()
        try:
            self._ws.send(packb(message))
        except ConnectionClosed as e:
            self.close()
            raise self._gone(f"closed the connection ({e})", connection_lost=True) from None
        try:
            return self._expect(self._ws, kind, self.timeout_s)
        except RemotePolicyError:
            # After a timeout the reply may still arrive later and would answer the next request.
            self.close()
            raise

    def close(self) -> None:
        """Closes the connection (the next call reconnects)."""
        ws, self._ws = self._ws, None
        if ws is not None:
            try:
                ws.close()
            except Exception:  # noqa: BLE001 - the peer is gone already; nothing to release
                pass

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the policy seam --------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        """What the server told on connect: camera_names, image_size, n_action_steps, ..."""
        if self._metadata is None:
            self._connect()
        return self._metadata

    @property
    def n_action_steps(self) -> int:
        return int(self.metadata["n_action_steps"])

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.metadata["camera_names"])

    def reset(self, seed: int) -> None:
        """Starts an episode on the server (reconnecting first if the connection was lost)."""
        if self._ws is None:
            self._connect()
        try:
            self._request({"type": "reset", "seed": int(seed)}, "reset")
        except RemotePolicyError as e:
            if not e.connection_lost:
                raise
            # A server restarted since the last episode: an episode start may reconnect.
            self._connect()
            self._request({"type": "reset", "seed": int(seed)}, "reset")

    def use_cameras(self, cameras) -> None:
        """Gives the station's camera specs (divla_drake.episode does, after each `reset`) to a
        server whose policy triangulates with them (a localizer pipeline, whose metadata carries
        the "camera_calibration" it uses until told otherwise); other servers need none."""
        if "camera_calibration" not in self.metadata:
            return
        specs = [dataclasses.asdict(c) if dataclasses.is_dataclass(c) else dict(c) for c in cameras]
        self._request({"type": "cameras", "cameras": specs}, "cameras")

    def infer(self, obs: dict) -> dict:
        """One policy query on the server.

        Args:
            obs: {"images": {camera: (S, S, 3) uint8}, "state": (D,), "instruction": str, ...}.

        Returns:
            The server's reply: "reasoning" (str), "actions" ((H, D) float32), "nan_count",
            "server_time_ms" and the policy's other fields.
        """
        t0 = time.perf_counter()
        reply = self._request({"type": "infer", "obs": obs}, "infer")
        self._check_fields(reply, INFER_FIELDS, "an infer reply")
        self.last_round_trip_ms = 1e3 * (time.perf_counter() - t0)
        self.last_server_time_ms = reply.get("server_time_ms")
        reply.pop("type", None)
        return reply


@functools.lru_cache(maxsize=8)
def shared_client(spec: str) -> RemotePolicy:
    """One client per process and 'ws://HOST:PORT[?timeout_s=N]', reused across episodes.

    Each episode starts with `reset(seed)`, which reconnects if the server restarted since.
    """
    return RemotePolicy.from_spec(spec)
