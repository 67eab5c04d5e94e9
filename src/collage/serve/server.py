"""A policy served over openpi's websocket protocol.

On connect the server sends the metadata (`collage.serve.metadata`) as one msgpack frame;
each request is one msgpack observation dict (numpy arrays as openpi's `msgpack_numpy`
encodes them), answered by `{"actions": float32 [action_chunk, action_dim], "server_timing":
{...}}`. openpi's policies are stateless, ours reads a history of `frame_stack`
observations: each connection keeps its own (the last `frame_stack` observations it sent),
`"reset": true` in a request starts a new episode, and the instruction comes from
`"prompt"` (openpi's key) or `"instruction"`, else the connection's last one, else the
server's default.

A request that cannot be answered gets one text frame naming the problem (openpi's client
raises it as a `RuntimeError`) and changes nothing: the connection stays open and usable.
A frame over the size limit closes that connection with code 1009 (the library refuses it
before reading it). Inference runs on one worker thread, so torch is never entered from two
connections at once; each connection has its own history. `GET /healthz` on the same port
answers 200 once the policy is warmed up (503 before). Stopping (SIGTERM/SIGINT in the CLI,
`stop()` otherwise) stops accepting, lets the calls in flight answer, then closes.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import http
import ipaddress
import logging
import signal
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from collage.errors import UserError
from collage.serve.metadata import server_metadata
from collage.serve.observation import (
    PROMPT_KEYS,
    RESERVED_KEYS,
    RESET_KEY,
    BadObservation,
    ObservationSpec,
)
from collage.serve.protocol import ProtocolError, packb, unpackb

log = logging.getLogger(__name__)

DEFAULT_PORT = 8000
DEFAULT_MAX_REQUEST_BYTES = 64 * 2**20
GOING_AWAY = 1001


class BadRequest(ValueError):
    """A request the server cannot act on (besides its observation)."""


def check_host(host: str, allow_remote: bool) -> bool:
    """Whether `host` is loopback-only; a host other machines can reach needs
    `allow_remote` (the protocol has no authentication)."""
    try:
        infos = socket.getaddrinfo(
            host or None, None, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )
    except socket.gaierror as err:
        raise UserError(f"--host {host!r}: cannot listen there ({err.strerror})") from err
    loopback = all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)
    if not loopback and not allow_remote:
        raise UserError(
            f"--host {host!r} accepts connections from other machines and the protocol has no "
            "authentication; pass --allow-remote to serve there anyway"
        )
    return loopback


@dataclass
class _Prepared:
    """A checked request, applied to its connection only once it has been answered."""

    reset: bool
    prompt: str | None
    obs: dict[str, np.ndarray] | None = None
    window: list[dict[str, np.ndarray]] | None = None
    instruction: str | None = None


class _Session:
    """One connection's episode: its observation history and its last instruction."""

    def __init__(
        self,
        spec: ObservationSpec,
        frame_stack: int,
        default_prompt: str | None,
        instructions: list[str],
    ) -> None:
        self.spec = spec
        self.history: deque[dict[str, np.ndarray]] = deque(maxlen=frame_stack)
        self.prompt: str | None = None
        self.default_prompt = default_prompt
        self.instructions = instructions
        self.prev_total_ms: float | None = None

    def prepare(self, msg: Mapping[Any, Any]) -> _Prepared:
        reset = msg.get(RESET_KEY, False)
        if not isinstance(reset, bool | np.bool_):
            raise BadRequest(f"{RESET_KEY!r} must be true or false, got {type(reset).__name__}")
        prompts = {k: msg[k] for k in PROMPT_KEYS if msg.get(k) is not None}
        for key, value in prompts.items():
            if not isinstance(value, str):
                raise BadRequest(f"{key!r} must be a string, got {type(value).__name__}")
        if len(set(prompts.values())) > 1:
            raise BadRequest(f"'prompt' and 'instruction' differ: {prompts}")
        prompt = str(next(iter(prompts.values()))) if prompts else None
        if not any(k not in RESERVED_KEYS for k in msg):
            if reset:  # {"reset": true} alone: start a new episode, no actions
                return _Prepared(reset=True, prompt=prompt)
            raise BadObservation(
                f"the request holds no observation (the policy reads {', '.join(self.spec.keys)}"
                f'; send {{"{RESET_KEY}": true}} alone to start a new episode)'
            )
        history = [] if reset else list(self.history)
        obs = self.spec.check(msg, previous=history[-1] if history else None)
        instruction = prompt or self.prompt or self.default_prompt
        if instruction is None:
            raise BadRequest(
                f"no 'prompt' in this request or earlier ones on this connection, and no default"
                f" (the policy was trained on {len(self.instructions)} instructions: "
                f"{', '.join(repr(i) for i in self.instructions[:5])}"
                f"{', ...' if len(self.instructions) > 5 else ''})"
            )
        window = [*history, obs][-(self.history.maxlen or 1) :]
        return _Prepared(
            reset=bool(reset), prompt=prompt, obs=obs, window=window, instruction=instruction
        )

    def commit(self, p: _Prepared) -> None:
        if p.reset:
            self.history.clear()
        if p.obs is not None:
            self.history.append(p.obs)
        if p.prompt is not None:
            self.prompt = p.prompt


@dataclass(frozen=True)
class Ready:
    """What the server reports once it listens and is warmed up."""

    host: str
    port: int
    loopback: bool
    warmup_ms: float
    instructions: int


class PolicyServer:
    """Serves `policy` (a `CheckpointPolicy`: `.spec`, `.cameras`, `policy(history,
    instruction)`) on `host:port` (port 0: a free one, see `.port` once listening)."""

    def __init__(
        self,
        policy: Any,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        allow_remote: bool = False,
        max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
        default_prompt: str | None = None,
        shutdown_grace_s: float = 30.0,
    ) -> None:
        if not 0 <= port <= 65535:
            raise UserError(f"--port: must be 0..65535, got {port}")
        if max_request_bytes <= 0:
            raise UserError(f"max request size must be positive, got {max_request_bytes}")
        # One name, one socket: "localhost" could bind IPv4 and IPv6 on different free ports.
        self.host = "127.0.0.1" if host == "localhost" else host
        self.loopback = check_host(self.host, allow_remote)
        self.policy = policy
        self.spec = ObservationSpec.of(policy)
        self.frame_stack = int(policy.spec.model.frame_stack)
        self.instructions = list(policy.spec.instructions)
        if default_prompt is None and len(self.instructions) == 1:
            default_prompt = self.instructions[0]
        self.default_prompt = default_prompt
        self.max_request_bytes = int(max_request_bytes)
        self.requested_port = port
        self.port: int | None = None
        self.shutdown_grace_s = shutdown_grace_s
        self.metadata = server_metadata(
            policy, max_request_bytes=self.max_request_bytes, default_prompt=default_prompt
        )
        self._packed_metadata = packb(self.metadata)
        # One worker: torch is entered by one call at a time, in arrival order.
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="collage-infer")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready: asyncio.Event | None = None
        self._stop: asyncio.Event | None = None
        self._stopping = False
        self._open: set[ServerConnection] = set()
        self._busy: set[ServerConnection] = set()

    # -- lifecycle -------------------------------------------------------------------------

    async def run(
        self,
        *,
        on_listening: Callable[[PolicyServer], None] | None = None,
        on_ready: Callable[[Ready], None] | None = None,
        handle_signals: bool = False,
    ) -> None:
        """Listen, warm up, serve until `stop()` (or SIGTERM/SIGINT with `handle_signals`),
        then finish the calls in flight and return."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._ready = asyncio.Event()
        self._stop = asyncio.Event()
        try:
            server = await serve(
                self._handle,
                self.host,
                self.requested_port,
                compression=None,  # as openpi: frames are mostly incompressible arrays
                max_size=self.max_request_bytes,
                process_request=self._http,
            )
        except OSError as err:
            raise UserError(_bind_error(self.host, self.requested_port, err)) from err
        signals = (signal.SIGTERM, signal.SIGINT) if handle_signals else ()
        for sig in signals:
            loop.add_signal_handler(sig, self.stop)
        try:
            self.port = int(server.sockets[0].getsockname()[1])
            if on_listening is not None:
                on_listening(self)
            warmup_ms = await loop.run_in_executor(self._executor, self._warm_up)
            self._ready.set()
            if on_ready is not None:
                on_ready(
                    Ready(self.host, self.port, self.loopback, warmup_ms, len(self.instructions))
                )
            await self._stop.wait()
            await self._shut_down(server)
        finally:
            for sig in signals:
                loop.remove_signal_handler(sig)
            server.close()  # idempotent; here for a warm-up that failed
            self._executor.shutdown(wait=True)

    def stop(self) -> None:
        """Ask a running server to stop (from any thread)."""
        loop, stop = self._loop, self._stop
        if loop is None or stop is None:
            return
        if _running(loop):  # a signal handler, or a callback on the server's loop
            stop.set()
        else:
            loop.call_soon_threadsafe(stop.set)

    async def _shut_down(self, server: Server) -> None:
        self._stopping = True
        server.close(close_connections=False)  # stop accepting; the open ones are ours
        idle = [ws for ws in self._open if ws not in self._busy]
        for ws in idle:  # a busy one closes itself once its answer is sent
            await ws.close(GOING_AWAY, "server shutting down")
        try:
            await asyncio.wait_for(server.wait_closed(), self.shutdown_grace_s)
        except TimeoutError:
            log.warning("calls still running after %.0f s; closing", self.shutdown_grace_s)

    def _warm_up(self) -> float:
        """One forward pass on a blank observation, so the first real call does not pay for
        building the model (and a frozen visual encoder); the training instructions'
        embeddings come with the checkpoint."""
        instruction = self.default_prompt or next(iter(self.instructions), None)
        if instruction is None:
            return 0.0
        from collage.policy.interface import blank_observation

        cfg = self.policy.spec.model
        side = getattr(self.policy, "render_size", 0) or cfg.image_size or 64
        obs = blank_observation(
            self.spec.interface, lowdim_width=self.spec.lowdim_dim, frame_side=side
        )
        t0 = time.perf_counter()
        self.policy([obs], instruction)
        self.policy.reset()  # the sampling stream and frame cache start fresh
        return (time.perf_counter() - t0) * 1000

    # -- HTTP and websocket handlers -------------------------------------------------------

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path != "/healthz":
            return None
        if self._ready is not None and self._ready.is_set() and not self._stopping:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        state = "shutting down" if self._stopping else "warming up"
        return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, f"{state}\n")

    async def _handle(self, ws: ServerConnection) -> None:
        assert self._ready is not None
        await self._ready.wait()  # a client that connects during warm-up waits for it
        if self._stopping:
            await ws.close(GOING_AWAY, "server shutting down")
            return
        session = _Session(self.spec, self.frame_stack, self.default_prompt, self.instructions)
        self._open.add(ws)
        log.info("connection from %s", ws.remote_address)
        try:
            await ws.send(self._packed_metadata)
            while not self._stopping:
                data = await ws.recv()
                self._busy.add(ws)
                try:
                    t0 = time.perf_counter()
                    reply = await self._answer(session, data, t0)
                    await ws.send(reply)
                    session.prev_total_ms = (time.perf_counter() - t0) * 1000
                finally:
                    self._busy.discard(ws)
        except ConnectionClosed:
            pass  # the client left, perhaps mid-request: its answer is dropped, nobody else's
        finally:
            self._open.discard(ws)
            log.info("connection from %s closed", ws.remote_address)
        if self._stopping:
            await ws.close(GOING_AWAY, "server shutting down")

    async def _answer(self, session: _Session, data: str | bytes, t0: float) -> bytes | str:
        """The reply frame: msgpack bytes, or a text frame naming what was wrong."""
        if isinstance(data, str):
            return "bad request: expected a binary msgpack frame, got a text frame"
        try:
            msg = unpackb(data)
            if not isinstance(msg, dict):
                raise BadRequest(
                    f"a request must be a map (an observation dict), got {type(msg).__name__}"
                )
            prepared = session.prepare(msg)
        except BadObservation as err:
            return f"bad observation: {err}"
        except (ProtocolError, BadRequest) as err:
            return f"bad request: {err}"
        timing: dict[str, float] = {}
        if session.prev_total_ms is not None:
            timing["prev_total_ms"] = session.prev_total_ms  # as openpi: includes the send
        if prepared.window is None:
            session.commit(prepared)
            return packb({RESET_KEY: True, "server_timing": timing})
        assert self._loop is not None and prepared.instruction is not None
        queued = time.perf_counter()
        try:
            actions, started, infer_ms = await self._loop.run_in_executor(
                self._executor, self._infer, prepared.window, prepared.instruction
            )
        except UserError as err:  # e.g. an instruction not seen in training
            return f"bad request: {err}"
        except Exception as err:
            log.exception("inference failed")
            return f"internal error: {type(err).__name__}: {err}"
        session.commit(prepared)
        timing.update(
            infer_ms=infer_ms, queue_ms=(started - queued) * 1000, decode_ms=(queued - t0) * 1000
        )
        return packb({"actions": actions, "server_timing": timing})

    def _infer(
        self, window: list[dict[str, np.ndarray]], instruction: str
    ) -> tuple[np.ndarray, float, float]:
        started = time.perf_counter()
        actions = np.asarray(self.policy(window, instruction), np.float32)
        return actions, started, (time.perf_counter() - started) * 1000


def _running(loop: asyncio.AbstractEventLoop) -> bool:
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False


def _bind_error(host: str, port: int, err: OSError) -> str:
    if err.errno == errno.EADDRINUSE:
        return (
            f"port {port} on {host} is in use (pick another with --port, or --port 0 for "
            "a free one)"
        )
    if err.errno == errno.EADDRNOTAVAIL:
        return f"--host {host!r} is not an address of this machine"
    if err.errno == errno.EACCES:
        return f"port {port} on {host}: permission denied (ports below 1024 need privileges)"
    return f"cannot listen on {host}:{port} ({err.strerror or err})"


class RunningServer:
    """A `PolicyServer` running on a thread of its own (tests, benchmarks, notebooks);
    a context manager that stops it on exit."""

    def __init__(self, server: PolicyServer, timeout: float = 60.0) -> None:
        self.server = server
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.info: Ready | None = None
        self._thread = threading.Thread(target=self._main, name="collage-serve", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"the server did not get ready within {timeout:.0f} s")
        if self._error is not None:
            raise self._error

    def _main(self) -> None:
        def ready(info: Ready) -> None:
            self.info = info
            self._ready.set()

        try:
            asyncio.run(self.server.run(on_ready=ready))
        except BaseException as err:
            self._error = err
            self._ready.set()

    @property
    def port(self) -> int:
        assert self.server.port is not None
        return self.server.port

    def stop(self, timeout: float = 60.0) -> None:
        self.server.stop()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"the server did not stop within {timeout:.0f} s")
        if self._error is not None:
            raise self._error

    def __enter__(self) -> RunningServer:
        return self

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(TimeoutError):
            self.stop()
