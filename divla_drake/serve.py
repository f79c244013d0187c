"""Policy server: `python -m divla_drake.serve --policy PATH --port 8000`.

Serves a DiVLA checkpoint's, or a pixel DiVLA pipeline's (``{"policy", "encoder"}``, such as the
sorting default `divla_drake/checkpoints/divla_tiny`), `infer(obs) -> {"reasoning", "actions"}`
over a websocket, so the
simulation (`python -m divla_drake.eval sorting --policy ws://HOST:8000`) and the network can
run on different machines, e.g. the policy on a GPU host. The wire protocol and its msgpack /
numpy codec live in `divla_drake.systems.remote_policy`, beside the client.

Every connection gets its own `DiVLAPolicy` over the one loaded model, so its `reset(seed)`
and reasoning cache belong to that client alone: episodes stay deterministic however many
clients share the server. Inference runs on one worker thread (queries are serialised, as the
model's CPU threads are a shared resource), off the event loop so pings keep being answered.
Each reply carries "server_time_ms", the time `infer` took on the server.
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
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from divla_drake.systems.remote_policy import MAX_MESSAGE_BYTES, packb, unpackb

log = logging.getLogger(__name__)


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
    """

    def __init__(self, make_policy: Callable[[], object], metadata: dict, *, host: str = "127.0.0.1",
                 port: int = 8000):
        self._make_policy = make_policy
        self.metadata = dict(metadata)
        self.host = host
        self.port = int(port)
        # One inference thread: queries from several clients run one after another.
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str = "cpu", host: str = "127.0.0.1",
                        port: int = 8000) -> PolicyServer:
        """Loads a checkpoint directory once; connections share its model. A pixel pipeline
        directory (:meth:`from_pipeline`) is served too."""
        from divla_drake.policies.resolve import PIPELINE_FILE

        if (Path(path) / PIPELINE_FILE).is_file():
            return cls.from_pipeline(path, host=host, port=port)
        from divla_drake.models.divla.checkpoint import load_checkpoint
        from divla_drake.models.divla.policy import DiVLAPolicy

        model = load_checkpoint(path, device=device)
        probe = DiVLAPolicy(model)  # validates the normalisation statistics now, not per client
        metadata = {"camera_names": list(probe.camera_names), "image_size": probe.image_size,
                    "n_action_steps": probe.n_action_steps, "action_dim": probe.action_dim,
                    "state_dim": probe.state_dim, "horizon": probe.horizon,
                    "embodiment": probe.embodiment, "checkpoint": str(path)}
        return cls(lambda: DiVLAPolicy(model), metadata, host=host, port=port)

    @classmethod
    def from_pipeline(cls, path: str | Path, *, host: str = "127.0.0.1", port: int = 8000) -> PolicyServer:
        """A pixel DiVLA pipeline (its frozen encoder, then the policy over the image tokens): it
        needs nothing but what the wire carries (the views, the joint state, the instruction).
        Connections share the networks; each gets its own episode state (:meth:`PixelPolicy.fork`),
        so its generator and reasoning belong to that client alone."""
        from divla_drake.policies.pixel import PixelPolicy
        from divla_drake.policies.resolve import resolve_policy

        probe = resolve_policy(str(path))
        if not isinstance(probe, PixelPolicy):
            raise ValueError(f"{path} is not a pixel DiVLA pipeline")
        config = probe.policy.model.config
        metadata = {"camera_names": list(probe.encoder.camera_names),
                    "image_size": int(probe.encoder.cameras[0].width), "n_action_steps": probe.n_action_steps,
                    "horizon": int(config.decoder.horizon), "embodiment": config.embodiment.name,
                    "checkpoint": str(path)}  # its actions are joint targets whatever space it predicts in
        return cls(probe.fork, metadata, host=host, port=port)

    # -- per connection ---------------------------------------------------------------------------
    def _timed_infer(self, policy, obs: dict) -> dict:
        t0 = time.perf_counter()
        result = policy.infer(obs)
        return {**result, "server_time_ms": 1e3 * (time.perf_counter() - t0)}

    async def _answer(self, policy, data: bytes) -> dict:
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
            return {"type": "error", "error": f"unknown message type {kind!r}; expected reset or infer"}
        except Exception as e:  # noqa: BLE001 - a bad request fails that request, not the server
            return {"type": "error", "error": _one_line(e)}

    async def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = ws.remote_address
        log.info("client %s connected", peer)
        policy = self._make_policy()
        try:
            await ws.send(packb({"type": "metadata", **self.metadata}))
            async for data in ws:
                await ws.send(packb(await self._answer(policy, data)))
        except ConnectionClosed:
            pass  # the client went away mid-reply; its policy state goes with it
        log.info("client %s disconnected", peer)

    # -- lifecycle --------------------------------------------------------------------------------
    async def serve(self, ready: Callable[[str], None] | None = None) -> None:
        """Serves until `stop()`; calls `ready(url)` once listening."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(self._handle, self.host, self.port, compression=None,
                         max_size=MAX_MESSAGE_BYTES) as server:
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.serve", description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="DiVLA checkpoint directory, or a pixel DiVLA pipeline directory")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1; 0.0.0.0 serves other machines)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port)")
    p.add_argument("--device", default="cpu", help="torch device of the model (cpu, cuda, ...)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's); match the client's for bit-identical runs")
    return p


def _unservable(path: Path) -> str | None:
    """Why ``path`` is a policy directory that serve cannot serve (it serves DiVLA checkpoints and
    pixel DiVLA pipelines), or None."""
    import json

    from divla_drake.models.baselines.checkpoint import is_privileged_checkpoint
    from divla_drake.policies.resolve import PIPELINE_FILE

    if (path / PIPELINE_FILE).is_file():
        try:
            behind_localizer = "localizer" in json.loads((path / PIPELINE_FILE).read_text())
        except (ValueError, TypeError):
            behind_localizer = False  # a damaged pipeline.json: loading it names the problem
        if not behind_localizer:
            return None
        return (f"{str(path)!r} is a localizer pipeline ({PIPELINE_FILE}: a slot policy behind a camera "
                f"localizer, which triangulates with the station's camera calibration, and the wire does "
                f"not carry it), which serve cannot serve; serve takes a DiVLA checkpoint or a pixel "
                f"DiVLA pipeline ({{\"policy\", \"encoder\"}}). Run it in process instead: "
                f"python -m divla_drake.eval sorting --policy {path}")
    if is_privileged_checkpoint(path):
        return (f"{str(path)!r} is a slot-policy (privileged) checkpoint, which serve cannot serve yet; "
                f"serve takes a DiVLA checkpoint directory. Run it in process instead: "
                f"python -m divla_drake.eval sorting --policy {path}")
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.port <= 65535:
        print(f"error: --port must be in [0, 65535], got {args.port}", file=sys.stderr)
        return 2
    if args.threads is not None and args.threads < 1:
        print(f"error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    if not Path(args.policy).is_dir():
        print(f"error: policy checkpoint {args.policy!r} does not exist; pass the directory of a "
              f"checkpoint to --policy", file=sys.stderr)
        return 2
    unservable = _unservable(Path(args.policy))
    if unservable:
        print(f"error: {unservable}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    import torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        server = PolicyServer.from_checkpoint(args.policy, device=args.device, host=args.host,
                                              port=args.port)
    except (ValueError, KeyError, FileNotFoundError, RuntimeError) as e:
        # A CheckpointError names the file and the fix already; others need their type to make sense.
        reason = (" ".join(str(e).split()) if type(e).__name__ in ("CheckpointError", "PolicyLoadError")
                  else _one_line(e))
        print(f"error: cannot load policy checkpoint {args.policy!r}: {reason}", file=sys.stderr)
        return 2

    def ready(url: str) -> None:
        # Flushed: a parent process (a test, a launcher) reads the port from this line.
        where = " (all interfaces)" if args.host in ("0.0.0.0", "") else ""
        print(f"serving {args.policy} on {url}{where} ({torch.get_num_threads()} torch threads)", flush=True)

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
