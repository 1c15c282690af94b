"""Run a ``PolicyServer`` on its own event loop in a background thread (tests, benchmarks, demos).

with BackgroundServer(ServerSettings(port=0, metrics_port=-1), policy=policy) as srv:
    channel = grpc.insecure_channel(srv.target)
"""

from __future__ import annotations

import asyncio
import threading
from typing import TYPE_CHECKING, Any, Callable, Coroutine, Optional, TypeVar

from .settings import ServerSettings

if TYPE_CHECKING:
    from atlasvla.model.policy import AtlasPolicy

    from .lifecycle import PolicyServer

_T = TypeVar("_T")

__all__ = ["BackgroundServer"]


class BackgroundServer:
    """A ``PolicyServer`` (``policy`` / ``loader`` as there) serving from its own event loop thread.

    ``server`` and ``loop`` are set once ``start()`` returns.
    """

    def __init__(
        self,
        settings: ServerSettings,
        *,
        policy: Optional[AtlasPolicy] = None,
        loader: Optional[Callable[[], AtlasPolicy]] = None,
        use_uvloop: bool = True,
    ) -> None:
        self.settings = settings
        self._policy = policy
        self._loader = loader
        self._use_uvloop = use_uvloop
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._server: Optional[PolicyServer] = None
        self._thread: Optional[threading.Thread] = None
        self._started = threading.Event()
        self._error: Optional[BaseException] = None

    @property
    def server(self) -> PolicyServer:
        if self._server is None:
            raise RuntimeError("the background server is not started")
        return self._server

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            raise RuntimeError("the background server is not started")
        return self._loop

    @property
    def port(self) -> int:
        return int(self.server.port or 0)

    @property
    def target(self) -> str:
        host = self.settings.host
        return f"{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}"

    @property
    def metrics_port(self) -> Optional[int]:
        return self.server.metrics_port

    def _new_loop(self) -> asyncio.AbstractEventLoop:
        if self._use_uvloop:
            try:
                import uvloop
            except ImportError:  # pragma: no cover - platforms without uvloop
                return asyncio.new_event_loop()
            return uvloop.new_event_loop()
        return asyncio.new_event_loop()

    def _main(self) -> None:
        loop = self._new_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        from .lifecycle import PolicyServer

        async def boot() -> None:
            server = PolicyServer(self.settings, policy=self._policy, loader=self._loader)
            self._server = server
            await server.start()

        try:
            loop.run_until_complete(boot())
        except BaseException as exc:  # re-raised by start() in the caller's thread
            self._error = exc
            self._started.set()
            return
        self._started.set()
        loop.run_forever()
        # after stop(): let cancelled tasks unwind
        pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
        for t in pending:
            t.cancel()
        if pending:
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        loop.close()

    def run_coro(self, coro: Coroutine[Any, Any, _T], timeout: Optional[float] = None) -> _T:
        """Run ``coro`` on the server's loop and wait for its result."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def start(self, wait_ready: bool = True, timeout: float = 120.0) -> "BackgroundServer":
        self._thread = threading.Thread(target=self._main, name="atlasvla-server-loop", daemon=True)
        self._thread.start()
        self._started.wait(timeout)
        if self._error is not None:
            raise self._error
        if wait_ready:
            self.run_coro(self.server.wait_ready(), timeout)
        return self

    def drain(self, grace: float = 5.0, delay: float = 0.0, timeout: float = 60.0) -> None:
        self.run_coro(self.server.drain(grace=grace, delay=delay), timeout)

    def stop(self, grace: float = 1.0) -> None:
        loop = self._loop
        if loop is None or self._thread is None:
            return
        if loop.is_running():
            try:
                if self._server is not None:
                    self.drain(grace=grace)
            finally:
                loop.call_soon_threadsafe(loop.stop)
        self._thread.join(30)

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
