"""``atlasvla serve``: run the policy service until SIGTERM / SIGINT, then drain.

Prints one line ``atlasvla serve: listening on HOST:PORT`` (and ``metrics on http://...``) to stdout once the
ports are bound (useful with ``--port 0``), and ``atlasvla serve: ready`` once the model is loaded.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import os
import signal
import sys

from .settings import ServerSettings, add_settings_arguments, settings_from_args

__all__ = ["add_arguments", "run", "serve"]

log = logging.getLogger("atlasvla.server")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_settings_arguments(parser)


def _configure_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


async def serve(settings: ServerSettings) -> int:
    from .lifecycle import PolicyServer

    try:
        server = PolicyServer(settings)
        await server.start()
    except (OSError, RuntimeError, ValueError) as exc:  # unreadable TLS / token files, port in use ...
        log.error("could not start the server: %s", exc)
        print(f"atlasvla serve: could not start: {exc}", file=sys.stderr, flush=True)
        return 1
    print(f"atlasvla serve: listening on {server.address}", flush=True)
    if server.metrics_port:
        print(
            f"atlasvla serve: metrics on http://{settings.metrics_host or settings.host}:{server.metrics_port}/metrics",
            flush=True,
        )
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()

    def _on_signal(signame: str) -> None:
        if not stop.is_set():
            log.info("%s received: draining", signame)
            print(f"atlasvla serve: {signame} received, draining", flush=True)
        else:  # a second signal: skip the drain delay
            log.info("%s received again: ending the drain delay", signame)
            server.skip_drain_delay()
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, _on_signal, sig.name)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - non-unix
            signal.signal(sig, lambda *_: loop.call_soon_threadsafe(_on_signal, "signal"))

    ready = asyncio.ensure_future(server.wait_ready())
    stopping = asyncio.ensure_future(stop.wait())
    await asyncio.wait((ready, stopping), return_when=asyncio.FIRST_COMPLETED)
    if ready.done():
        failed = ready.exception()
        if failed is not None:  # logged by the server, with a traceback only when it is a bug
            print(f"atlasvla serve: {failed}", file=sys.stderr, flush=True)
            await server.drain(grace=0)
            return 1
        frozen = settle_heap()
        log.info("moved %d startup objects out of the garbage collector's scans", frozen)
        print("atlasvla serve: ready", flush=True)
    await stopping
    await server.drain()
    print("atlasvla serve: stopped", flush=True)
    return 0


def settle_heap() -> int:
    """Collect the garbage of startup, then freeze every object alive (the model, the libraries, the server):
    the collector's full passes stop scanning them. With ~180,000 such objects a full pass otherwise takes
    ~75 ms on one core while holding the GIL, stalling every step in flight. Returns the frozen count."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def _quiet_openmp() -> None:
    """Make idle OpenMP (torch intra-op) threads sleep instead of spin, unless the user chose otherwise.

    Must run before torch is imported: spinning idle threads compete with the event loop and the inference
    worker for the cores and stall steps on a machine shared with other work.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def run(args: argparse.Namespace) -> int:
    _quiet_openmp()
    try:
        settings = settings_from_args(args)
    except Exception as exc:  # pydantic ValidationError / ValueError: a usage error, no traceback
        print(f"atlasvla serve: invalid settings: {exc}", file=sys.stderr)
        return 2
    _configure_logging(settings.log_level)
    try:
        import uvloop
    except ImportError:  # pragma: no cover - windows
        return int(asyncio.run(serve(settings)))
    return int(uvloop.run(serve(settings)))
