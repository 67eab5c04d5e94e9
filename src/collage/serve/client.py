"""A client of `collage serve` (or any server of openpi's websocket policy protocol) for
robots without openpi installed: a plain synchronous websockets connection.

    with PolicyClient("127.0.0.1", 8000) as policy:
        policy.reset()                                   # a new episode
        actions = policy.infer({"state": s, "image/front": rgb, "prompt": "..."})["actions"]
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from types import TracebackType
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from collage.serve.observation import RESET_KEY
from collage.serve.protocol import packb, unpackb


class ServerError(RuntimeError):
    """The server answered a request with an error (the connection stays usable)."""


class ConnectionLost(ServerError):
    """The server closed the connection (stopping, or a request over its size limit)."""


class PolicyClient:
    """One connection to a policy server; `.metadata` is what it sent on connect.

    `host` may be a full `ws://host:port` address (then `port` is appended only if given,
    as openpi's client does). Connecting retries for `connect_timeout` seconds while
    nothing listens yet; each answer is awaited for at most `timeout` seconds.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        *,
        timeout: float = 60.0,
        connect_timeout: float = 30.0,
    ) -> None:
        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            self.uri += f":{port}"
        self.timeout = timeout
        self._ws = self._connect(connect_timeout)
        # The server sends its metadata once warmed up: a fresh server may take a while.
        self.metadata: dict[str, Any] = self._receive(max(timeout, connect_timeout))

    def _connect(self, connect_timeout: float) -> ClientConnection:
        deadline = time.monotonic() + connect_timeout
        while True:
            try:
                ws = connect(
                    self.uri, compression=None, max_size=None, open_timeout=connect_timeout
                )
                # Held past this call, closed by close(): entering it says so (websockets
                # 17.1 warns about a bare connect(); older ones return self, as here).
                return ws.__enter__()
            except ConnectionRefusedError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.2)

    def _lost(self, err: ConnectionClosed) -> ConnectionLost:
        """The server's close, with its code and reason, whether it came before a send
        or during the wait for an answer."""
        rcvd = err.rcvd
        why = f"code {rcvd.code}: {rcvd.reason or 'no reason'}" if rcvd else "no close frame"
        return ConnectionLost(f"{self.uri}: the server closed the connection ({why})")

    def _receive(self, timeout: float) -> Any:
        try:
            frame = self._ws.recv(timeout=timeout)
        except ConnectionClosed as err:
            raise self._lost(err) from err
        if isinstance(frame, str):  # the protocol's error answer
            raise ServerError(frame)
        return unpackb(frame)

    def _call(self, request: Mapping[str, Any]) -> dict[str, Any]:
        try:
            self._ws.send(packb(dict(request)))
        except ConnectionClosed as err:  # the server's close frame came before the send
            raise self._lost(err) from err
        reply = self._receive(self.timeout)
        if not isinstance(reply, dict):
            raise ServerError(f"expected a map from the server, got {type(reply).__name__}")
        return reply

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """One observation (with "prompt" and, at an episode's start, "reset": True) →
        the server's answer: {"actions": [action_chunk, action_dim], "server_timing": …}."""
        return self._call(obs)

    def reset(self) -> None:
        """Start a new episode: the server forgets this connection's history."""
        reply = self._call({RESET_KEY: True})
        if reply.get(RESET_KEY) is not True:
            raise ServerError(f"the server did not confirm the reset: {sorted(reply)}")

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
