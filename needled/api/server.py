"""uvicorn inside the daemon's own event loop, as a supervised task.

``uvicorn.run`` would own the loop and the signals; here the daemon owns both. The listening
socket is bound before the server task starts, so a busy port fails start-up with a clear error
(instead of uvicorn's ``sys.exit`` inside a task), and port 0 gives tests a free port.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Generator
from typing import Any

import uvicorn

from needled.supervisor import Supervisor


def listening_socket(host: str, port: int) -> socket.socket:
    """A TCP listener whose accepted connections get TCP_NODELAY. asyncio sets it only on
    sockets whose ``proto`` is IPPROTO_TCP, and ``socket.create_server`` leaves it 0: the
    response's headers and body then went out as two writes under Nagle, and every request
    on a kept-alive connection waited out the client's delayed ACK (44 ms a request, against
    1.2 ms on a fresh connection)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind((host, port))
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    return sock


class _EmbeddedServer(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        # The daemon handles SIGINT/SIGTERM itself and stops the server in order.
        yield


class ApiServer:
    name = "api"

    def __init__(self, app: Any, host: str, port: int, supervisor: Supervisor) -> None:
        self._app = app
        self.host = host
        self.port = port
        self._supervisor = supervisor
        self._server: _EmbeddedServer | None = None
        self._task: asyncio.Task[Any] | None = None
        self._config = uvicorn.Config(
            app, log_config=None, access_log=False, lifespan="off", ws="websockets-sansio"
        )

    def prepare(self) -> None:
        """uvicorn's own loading (its protocol modules, the app's wrapping), done before the
        MCU link starts: on the loop after it, it kept the heartbeat from running (see
        Daemon.start)."""
        if not self._config.loaded:
            self._config.load()

    async def start(self) -> None:
        try:
            sock = listening_socket(self.host, self.port)
        except OSError as exc:
            raise RuntimeError(f"API cannot listen on {self.host}:{self.port}: {exc}") from exc
        self.port = sock.getsockname()[1]
        self.prepare()
        self._server = _EmbeddedServer(self._config)
        self._task = self._supervisor.spawn("api", self._server.serve(sockets=[sock]))
        while not self._server.started:
            if self._task.done():
                self._task.result()  # re-raise why it could not start
                raise RuntimeError("API server ended during start-up")
            await asyncio.sleep(0.005)

    async def stop(self) -> None:
        if self._server is None or self._task is None:
            return
        self._supervisor.retire(self._task)
        # Event streams never end on their own: end them, or uvicorn waits out the grace
        # below and then cancels them mid-response (an ERROR traceback per stream).
        for sub in list(getattr(self._app.state, "streams", ())):
            sub.close()
        self._server.should_exit = True
        try:
            await asyncio.wait_for(asyncio.shield(self._task), timeout=3.0)
        except TimeoutError:
            self._server.force_exit = True
            self._task.cancel()
        self._server = None

    def health(self) -> dict[str, Any]:
        up = self._server is not None and self._server.started
        return {"ok": up, "detail": f"listening on {self.host}:{self.port}" if up else "down"}
