"""uvicorn inside the daemon, on a loop of its own in a thread of its own (``own_loop``, see
needled/api/loops.py for why), or on the daemon's control loop; a supervised task either way.

``uvicorn.run`` would own the loop and the signals; here the daemon owns both. The listening
socket is bound before the server starts, so a busy port fails start-up with a clear error
(instead of uvicorn's ``sys.exit`` inside a task), and port 0 gives tests a free port.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import socket
import threading
from collections.abc import Generator
from typing import Any

import uvicorn

from needled import realtime
from needled.api.loops import ApiLoop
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

    def __init__(
        self, app: Any, host: str, port: int, supervisor: Supervisor, own_loop: bool = True
    ) -> None:
        self._app = app
        self.host = host
        self.port = port
        self.own_loop = own_loop
        self._supervisor = supervisor
        self._server: _EmbeddedServer | None = None
        self._task: asyncio.Task[Any] | None = None
        self._loop: ApiLoop | None = None
        self._config = uvicorn.Config(
            app, log_config=None, access_log=False, lifespan="off", ws="websockets-sansio"
        )

    @property
    def loop(self) -> ApiLoop | None:
        """The loop HTTP is served on, when it has one of its own."""
        return self._loop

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
        server = self._server = _EmbeddedServer(self._config)
        if self.own_loop:
            self._task = self._supervisor.spawn("api", self._serve_on_own_loop(server, sock))
        else:
            self._task = self._supervisor.spawn("api", server.serve(sockets=[sock]))
        while not server.started:
            if self._task.done():
                self._task.result()  # re-raise why it could not start
                raise RuntimeError("API server ended during start-up")
            await asyncio.sleep(0.005)

    async def _serve_on_own_loop(self, server: _EmbeddedServer, sock: socket.socket) -> None:
        """Serve on an :class:`ApiLoop` in its own thread until the server ends; ends when it
        does, with its error."""
        loop = self._loop = ApiLoop(control=asyncio.get_running_loop())
        ended: concurrent.futures.Future[None] = concurrent.futures.Future()

        def run() -> None:
            # Not inherited (needled/realtime.py): just below the control loop's priority,
            # so the crowd's work never outranks the MCU's, and no other process on the PC
            # delays a STOP.
            realtime.below_control_thread()
            asyncio.set_event_loop(loop)
            error: BaseException | None = None
            try:
                loop.run_until_complete(server.serve(sockets=[sock]))
            except BaseException as exc:  # the supervisor's to report, on the control loop
                error = exc
            finally:
                loop.run_until_complete(loop.shutdown_asyncgens())
                loop.close()
            # Told once the loop is closed; no one may be waiting any more (cancelled).
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                if error is None:
                    ended.set_result(None)
                else:
                    ended.set_exception(error)

        threading.Thread(target=run, name="needled-api", daemon=True).start()
        await asyncio.wrap_future(ended)

    async def stop(self) -> None:
        if self._server is None or self._task is None:
            return
        self._supervisor.retire(self._task)
        # Event streams never end on their own: end them, or uvicorn waits out the grace
        # below and then cancels them mid-response (an ERROR traceback per stream). On the
        # loop that reads them, which also owns the set.
        self._on_server_loop(self._close_streams)
        self._server.should_exit = True
        try:
            await asyncio.wait_for(asyncio.shield(self._task), timeout=3.0)
        except TimeoutError:
            self._server.force_exit = True
            if self._loop is not None:  # its thread ends once uvicorn has
                await asyncio.wait([self._task], timeout=2.0)
            self._task.cancel()
        self._server = None

    def _close_streams(self) -> None:
        for sub in list(getattr(self._app.state, "streams", ())):
            sub.close()

    def _on_server_loop(self, fn: Any) -> None:
        loop = self._loop
        if loop is None:
            fn()
            return
        with contextlib.suppress(RuntimeError):  # already closed: its streams are gone
            loop.call_soon_threadsafe(fn)

    def health(self) -> dict[str, Any]:
        up = self._server is not None and self._server.started
        return {"ok": up, "detail": f"listening on {self.host}:{self.port}" if up else "down"}
