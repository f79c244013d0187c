"""Policy server: `python -m divla_drake.serve --policy SPEC --port 8000 [--protocol openpi]`.

Serves any policy `eval --policy` runs from observations alone (a DiVLA checkpoint; a pipeline
directory: the pixel DiVLA behind its encoder, such as the sorting default
`divla_drake/checkpoints/divla_tiny`, or a slot policy behind its localizer; ``CKPT?encoder=ENC``,
``CKPT?localizer=LOC``) over a websocket, so the simulation and the network can run on different
machines, e.g. the policy on a GPU host. Two protocols:

* ``divla_drake`` (the default): `eval --policy ws://HOST:8000`; the protocol and its codec are in
  `divla_drake.systems.remote_policy`, beside the client. It has reset and camera-calibration
  messages, so a localizer pipeline triangulates with the station's cameras (--camera-shift too).
* ``openpi``: openpi's websocket policy protocol (`divla_drake.systems.openpi_protocol`), for
  `openpi_client.WebsocketClientPolicy` and `eval --policy openpi://HOST:8000`.

The scripted expert and a slot policy over true object poses are refused: they read the
simulator's state, which no observation carries.

Every connection gets its own policy state over the one loaded model, so its `reset(seed)` and
reasoning cache belong to that client alone: episodes stay deterministic however many clients
share the server. Inference runs on one worker thread (queries are serialised, as the model's
CPU threads are a shared resource), off the event loop so pings keep being answered. Each reply
carries the time `infer` took on the server ("server_time_ms"; openpi: "server_timing").
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: on a 2-core machine shared with a simulation, the default active
# wait policy makes idle intra-op threads spin against it (see divla_drake/bench.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import asyncio
import concurrent.futures
import contextlib
import dataclasses
import logging
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

from divla_drake.systems.remote_policy import MAX_MESSAGE_BYTES, packb, unpackb

log = logging.getLogger(__name__)
PROTOCOLS = ("divla_drake", "openpi")
# Websocket close codes (RFC 6455): a peer speaking another protocol; a request the server failed.
CLOSE_POLICY_VIOLATION, CLOSE_INTERNAL_ERROR = 1008, 1011


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


class PolicyServer:
    """A websocket server around a policy factory (one policy object per connection).

    Args:
        make_policy: returns a fresh object with `infer(obs)` and `reset(seed)`.
        metadata: sent to each client on connect (camera_names, n_action_steps, ...).
        host: interface to listen on ("0.0.0.0" for every interface).
        port: TCP port; 0 picks a free one (see `port` once started).
        protocol: "divla_drake" (systems/remote_policy.py) or "openpi" (systems/openpi_protocol.py).
    """

    def __init__(self, make_policy: Callable[[], object], metadata: dict, *, host: str = "127.0.0.1",
                 port: int = 8000, protocol: str = "divla_drake"):
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol {protocol!r} is not one of {PROTOCOLS}")
        self._make_policy, self.protocol = make_policy, protocol
        self.metadata = dict(metadata)
        if protocol == "openpi":
            from divla_drake.systems.openpi_protocol import observation_keys

            self.metadata["observation_keys"] = observation_keys(self.metadata["camera_names"])
        self.host = host
        self.port = int(port)
        # One inference thread: queries from several clients run one after another.
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None

    @classmethod
    def from_spec(cls, spec: str | Path, *, device: str = "cpu", host: str = "127.0.0.1", port: int = 8000,
                  protocol: str = "divla_drake") -> PolicyServer:
        """Loads what `eval --policy SPEC` would run, once; connections share its networks, each with
        episode state of its own. SPEC is a DiVLA checkpoint, a pipeline directory (the pixel DiVLA
        behind its encoder, or a slot policy behind its localizer) or ``CKPT?encoder=ENC`` /
        ``CKPT?localizer=LOC``; a policy that reads the simulator's true state is refused (`Unservable`)."""
        make_policy, metadata = servable(str(spec), device=device)
        return cls(make_policy, metadata, host=host, port=port, protocol=protocol)

    from_checkpoint = from_spec  # the name of the checkpoint-only days

    # -- per connection ---------------------------------------------------------------------------
    def _timed_infer(self, policy, obs: dict) -> dict:
        t0 = time.perf_counter()
        result = policy.infer(obs)
        return {**result, "server_time_ms": 1e3 * (time.perf_counter() - t0)}

    def _use_cameras(self, policy, specs) -> bool:
        from divla_drake.scenario import CameraSpec

        if not hasattr(policy, "use_cameras"):
            return False
        policy.use_cameras([CameraSpec(**dict(c)) for c in specs])
        return True

    async def _answer(self, policy, data: bytes) -> dict | str:
        """The reply to one request: a message, or a text frame that ends the connection."""
        loop = asyncio.get_running_loop()
        try:
            message = unpackb(data)
            kind = message.get("type") if isinstance(message, dict) else None
            if kind == "reset":
                seed = int(message["seed"])
                await loop.run_in_executor(self._executor, policy.reset, seed)
                return {"type": "reset", "seed": seed}
            if kind == "infer":
                result = await loop.run_in_executor(self._executor, self._timed_infer, policy,
                                                     message["obs"])
                return {"type": "infer", **result}
            if kind == "cameras":
                used = await loop.run_in_executor(self._executor, self._use_cameras, policy, message["cameras"])
                return {"type": "cameras", "used": used}
            if isinstance(message, dict) and kind is None:
                # An openpi client's observation: it raises the text of a text frame as the error.
                return ("this server speaks divla_drake's own policy protocol; an openpi client "
                        "(openpi_client.WebsocketClientPolicy) needs python -m divla_drake.serve --protocol openpi")
            return {"type": "error", "error": f"unknown message type {kind!r}; expected reset, cameras or infer"}
        except Exception as e:  # noqa: BLE001 - a bad request fails that request, not the server
            return {"type": "error", "error": _one_line(e)}

    async def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = ws.remote_address
        log.info("client %s connected", peer)
        policy = self._make_policy()
        try:
            if self.protocol == "openpi":
                await self._handle_openpi(ws, policy)
                return
            await ws.send(packb({"type": "metadata", **self.metadata}))
            async for data in ws:
                reply = await self._answer(policy, data)
                if isinstance(reply, str):
                    await ws.send(reply)
                    await ws.close(CLOSE_POLICY_VIOLATION, "wrong protocol; see the previous frame")
                    break
                await ws.send(packb(reply))
        except ConnectionClosed:
            pass  # the client went away mid-reply; its policy state goes with it
        finally:
            log.info("client %s disconnected", peer)

    def _openpi_step(self, policy, state: dict, data) -> dict:
        """One openpi observation -> its reply (on the inference thread)."""
        from divla_drake.systems import openpi_protocol as openpi

        if not isinstance(data, bytes):
            raise openpi.ObservationError("got a text frame; an openpi observation is a msgpack-numpy binary frame")
        try:
            message = openpi.unpackb(data)
        except Exception as e:  # noqa: BLE001 - msgpack's errors, a bad array header: the client's fault
            raise openpi.ObservationError(f"the frame is not openpi msgpack-numpy ({_one_line(e)})") from None
        obs, seed = openpi.from_openpi(message, camera_names=self.metadata["camera_names"],
                                       image_size=self.metadata.get("image_size"),
                                       state_dim=self.metadata.get("state_dim"))
        if seed is not None and seed != state.get("seed"):
            policy.reset(seed)
            state["seed"] = seed
        t0 = time.monotonic()
        result = dict(policy.infer(obs))
        result["server_timing"] = {"infer_ms": 1e3 * (time.monotonic() - t0)}
        return result

    async def _handle_openpi(self, ws, policy) -> None:
        """openpi's `WebsocketPolicyServer` loop: metadata, then observation -> actions; an error is
        its text frame, and the connection closes (code 1011), as openpi's server does."""
        from divla_drake.systems import openpi_protocol as openpi

        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._executor, policy.reset, 0)  # a connection is one episode stream
        await ws.send(openpi.packb(self.metadata))
        state, prev_total_ms = {}, None
        async for data in ws:
            t0 = time.monotonic()
            try:
                reply = await loop.run_in_executor(self._executor, self._openpi_step, policy, state, data)
            except openpi.ObservationError as e:
                await self._openpi_fail(ws, f"ObservationError: {e}")
                return
            except Exception:  # noqa: BLE001 - reported to the client as openpi's server does
                await self._openpi_fail(ws, traceback.format_exc())
                return
            if prev_total_ms is not None:
                reply["server_timing"]["prev_total_ms"] = prev_total_ms
            await ws.send(openpi.packb(reply))
            prev_total_ms = 1e3 * (time.monotonic() - t0)

    @staticmethod
    async def _openpi_fail(ws, text: str) -> None:
        log.warning("openpi request failed: %s", text.strip().splitlines()[-1])
        await ws.send(text)
        await ws.close(CLOSE_INTERNAL_ERROR, "Internal server error. Traceback included in previous frame.")

    # -- lifecycle --------------------------------------------------------------------------------
    async def serve(self, ready: Callable[[str], None] | None = None) -> None:
        """Serves until `stop()`; calls `ready(url)` once listening."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(self._handle, self.host, self.port, compression=None, max_size=MAX_MESSAGE_BYTES,
                         process_request=_health_check) as server:
            self.port = server.sockets[0].getsockname()[1]
            if ready is not None:
                ready(self.url)
            await self._stop

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"ws://{host}:{self.port}"

    def stop(self) -> None:
        """Stops a running server (from any thread)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(lambda: stop.done() or stop.set_result(None))

    @contextlib.contextmanager
    def running(self, *, start_timeout_s: float = 30.0) -> Iterator[str]:
        """Runs the server on a background thread for the `with` block; yields its URL."""
        ready = threading.Event()
        failure: list[BaseException] = []

        def target():
            try:
                asyncio.run(self.serve(lambda _: ready.set()))
            except BaseException as e:  # noqa: BLE001 - handed to the waiting thread below
                failure.append(e)
                ready.set()

        thread = threading.Thread(target=target, name="policy-server", daemon=True)
        thread.start()
        if not ready.wait(start_timeout_s) or failure:
            self.stop()
            raise RuntimeError(f"policy server did not start on {self.host}:{self.port}"
                               + (f": {_one_line(failure[0])}" if failure else ""))
        try:
            yield self.url
        finally:
            self.stop()
            thread.join(timeout=10)


def _health_check(connection, request):
    """GET /healthz is answered "OK" over plain HTTP, as openpi's server does (for load balancers)."""
    import http

    return connection.respond(http.HTTPStatus.OK, "OK\n") if request.path == "/healthz" else None


class Unservable(ValueError):
    """A --policy value that a policy server cannot serve (the message says why and what to run)."""


def unservable_reason(spec: str) -> str | None:
    """Why ``spec`` names no policy a server can serve, when that shows without loading it."""
    if spec == "expert":
        return ("the scripted expert cannot be served: it reads the simulator's true state (object poses, "
                "its plan), which no observation carries; run it in process: python -m divla_drake.eval "
                "sorting --policy expert")
    if spec.startswith(("ws://", "wss://", "openpi://")):
        return f"{spec!r} is a policy server already; serve a checkpoint or pipeline directory"
    return None


def _privileged_reason(spec: str) -> str:
    return (f"{spec!r} is a slot policy over the objects' true poses (obs['object_poses'], read from the "
            f"simulator), which no observation carries; serve it behind its localizer (a pipeline directory "
            f"such as divla_drake/checkpoints/localizer_slot_policy, or {spec}?localizer=LOC), or run it in "
            f"process: python -m divla_drake.eval sorting --policy {spec}")


def servable(spec: str, *, device: str = "cpu") -> tuple[Callable[[], object], dict]:
    """(a factory of one policy per connection, the metadata sent on connect) for a --policy value.

    The factory's policies share the loaded networks; each has its own episode state (generator,
    reasoning cache, a localizer's tracks and calibration). A localizer pipeline triangulates with
    the camera calibration in its metadata's "camera_calibration" (its training cameras) until a
    client sends the station's (systems/remote_policy.RemotePolicy.use_cameras)."""
    from divla_drake.policies.adapters import is_divla_policy, observes_object_poses
    from divla_drake.policies.localized import LocalizedPolicy
    from divla_drake.policies.pixel import PixelPolicy
    from divla_drake.policies.resolve import resolve_policy

    reason = unservable_reason(spec)
    if reason:
        raise Unservable(reason)
    probe = resolve_policy(spec)
    if is_divla_policy(probe):
        from divla_drake.models.divla.checkpoint import load_checkpoint
        from divla_drake.models.divla.policy import DiVLAPolicy

        model = probe.model if device == "cpu" else load_checkpoint(spec, device=device)
        probe = DiVLAPolicy(model)  # validates the normalisation statistics now, not per client
        metadata = {"camera_names": list(probe.camera_names), "image_size": probe.image_size,
                    "n_action_steps": probe.n_action_steps, "action_dim": probe.action_dim,
                    "state_dim": probe.state_dim, "horizon": probe.horizon,
                    "embodiment": probe.embodiment, "checkpoint": spec}
        return (lambda: DiVLAPolicy(model)), metadata
    if isinstance(probe, (PixelPolicy, LocalizedPolicy)):
        config = probe.policy.model.config
        # Its actions are joint targets whatever space it predicts in.
        metadata = {"n_action_steps": probe.n_action_steps, "horizon": int(config.decoder.horizon),
                    "embodiment": config.embodiment.name, "checkpoint": spec}
        if isinstance(probe, PixelPolicy):
            cameras = probe.encoder.cameras
        else:
            cameras = probe.localizer.cameras
            metadata["camera_calibration"] = [dataclasses.asdict(c) for c in cameras]
        metadata.update(camera_names=[c.name for c in cameras], image_size=int(cameras[0].width))
        return probe.fork, metadata
    if observes_object_poses(probe):
        raise Unservable(_privileged_reason(spec))
    raise Unservable(f"{spec!r} loads a {type(probe).__name__}, which serve does not know how to serve")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.serve", description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True,
                   help="what eval --policy takes: a DiVLA checkpoint directory, a pipeline directory (pixel "
                        "DiVLA + encoder, or slot policy + localizer), CKPT?encoder=ENC or CKPT?localizer=LOC")
    p.add_argument("--protocol", default="divla_drake", choices=PROTOCOLS,
                   help="divla_drake (default; eval --policy ws://HOST:PORT) or openpi (openpi's websocket "
                        "protocol: openpi_client.WebsocketClientPolicy, eval --policy openpi://HOST:PORT)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1; 0.0.0.0 serves other machines)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port)")
    p.add_argument("--device", default="cpu", help="torch device of a DiVLA checkpoint's model (cpu, cuda, ...)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's); match the client's for bit-identical runs")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.port <= 65535:
        print(f"error: --port must be in [0, 65535], got {args.port}", file=sys.stderr)
        return 2
    if args.threads is not None and args.threads < 1:
        print(f"error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    reason = unservable_reason(args.policy)
    if reason:
        print(f"error: {reason}", file=sys.stderr)
        return 2
    path = args.policy if Path(args.policy).exists() else args.policy.split("?", 1)[0]
    if not Path(path).is_dir():
        print(f"error: policy checkpoint {path!r} does not exist; pass the directory of a "
              f"checkpoint to --policy", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    import torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        server = PolicyServer.from_spec(args.policy, device=args.device, host=args.host, port=args.port,
                                        protocol=args.protocol)
    except Unservable as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (ValueError, KeyError, FileNotFoundError, RuntimeError) as e:
        # A CheckpointError names the file and the fix already; others need their type to make sense.
        reason = (" ".join(str(e).split()) if type(e).__name__ in ("CheckpointError", "PolicyLoadError")
                  else _one_line(e))
        print(f"error: cannot load policy checkpoint {args.policy!r}: {reason}", file=sys.stderr)
        return 2

    def ready(url: str) -> None:
        # Flushed: a parent process (a test, a launcher) reads the port from this line.
        where = " (all interfaces)" if args.host in ("0.0.0.0", "") else ""
        print(f"serving {args.policy} on {url}{where}, {args.protocol} protocol "
              f"({torch.get_num_threads()} torch threads)", flush=True)

    try:
        asyncio.run(server.serve(ready))
    except OSError as e:
        print(f"error: cannot listen on {args.host}:{args.port} ({e.strerror or e})", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
