"""Run a ``PolicyServer`` on its own event loop in a background thread (tests, benchmarks, demos).

with BackgroundServer(ServerSettings(port=0, metrics_port=-1), policy=policy) as srv:
    channel = grpc.insecure_channel(srv.target)
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any, Optional

from .settings import ServerSettings

__all__ = ["BackgroundServer"]


class BackgroundServer:
    def __init__(
        self, settings: ServerSettings, *, policy: Any = None, loader: Any = None, use_uvloop: bool = True
    ) -> None:
        self.settings = settings
        self._policy = policy
        self._loader = loader
        self._use_uvloop = use_uvloop
        self.loop: Optional[asyncio.AbstractEventLoop] = None
        self.server = None
        self._thread: Optional[threading.Thread] = None
        self._started = threading.Event()
        self._error: Optional[BaseException] = None

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def target(self) -> str:
        host = self.settings.host
        return f"{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}"

    @property
    def metrics_port(self) -> Optional[int]:
        return self.server.metrics_port

    def _main(self) -> None:
        if self._use_uvloop:
            try:
                import uvloop

                self.loop = uvloop.new_event_loop()
            except ImportError:  # pragma: no cover
                self.loop = asyncio.new_event_loop()
        else:
            self.loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self.loop)
        from .service import PolicyServer

        async def boot() -> None:
            self.server = PolicyServer(self.settings, policy=self._policy, loader=self._loader)
            await self.server.start()

        try:
            self.loop.run_until_complete(boot())
        except BaseException as exc:
            self._error = exc
            self._started.set()
            return
        self._started.set()
        self.loop.run_forever()
        # after stop(): let cancelled tasks unwind
        pending = [t for t in asyncio.all_tasks(self.loop) if not t.done()]
        for t in pending:
            t.cancel()
        if pending:
            self.loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        self.loop.close()

    def run_coro(self, coro, timeout: Optional[float] = None) -> Any:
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
        if self.loop is None or self._thread is None:
            return
        if self.loop.is_running():
            try:
                self.drain(grace=grace)
            finally:
                self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(30)

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
