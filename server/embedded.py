"""A real FAPC server on a free local port, for ``fapc demo``, the load tester and tests.

::

    with EmbeddedServer(embedded_config(), mode="thread") as server:
        with Client(server.target) as client: ...

``mode="thread"`` runs the grpc.aio server on its own event loop in a thread of this
process (starts fastest: no second torch import); ``mode="process"`` runs it in a spawned
subprocess so the client's work (encoding, decoding, statistics) and the server do not
share one interpreter lock, as when they run on different machines. Either way it is
the production server built by :func:`fapc.server.app.create_server`, reached over TCP.
The client package never imports this module: ``fapc demo`` and ``fapc-loadtest
--embedded`` import it when they start one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from multiprocessing.connection import Connection
from typing import Any, Literal

from fapc.server.config import (
    LimitsConfig,
    MetricsConfig,
    ModelSettings,
    ServerConfig,
    WorkersConfig,
    physical_memory_bytes,
)

logger = logging.getLogger(__name__)

UNTRAINED = "untrained"  # fapc.server.app's name of the randomly initialised network
EMBEDDED_BYTES_PER_POINT = 512  # a map point's allocation, light model, with headroom


def shipped_weights_present() -> bool:
    from fapc.model import DEFAULT_WEIGHTS

    return DEFAULT_WEIGHTS.exists()


def embedded_config(*, weights: str | None = None, workers: int = 0, max_sessions: int = 16,
                    points_per_frame: int = 0, log_level: str = "WARNING") -> ServerConfig:
    """A server config for a local embedded server: 127.0.0.1, a free port, no metrics port.

    Args:
        weights: a weights file, ``"untrained"``, or None = the shipped weights (the
            untrained network when they are missing; a warning says so).
        workers: the worker pool size; 0 = the server's default (one per core).
        points_per_frame: the sessions' default points per frame; 0 = the server's.
    """
    if weights is None:
        weights = "" if shipped_weights_present() else UNTRAINED
        if weights == UNTRAINED:
            logger.warning("shipped weights missing: the embedded server runs an untrained "
                           "network (labels are meaningless)")
    segmenter = ServerConfig().segmenter
    if points_per_frame:
        segmenter = replace(segmenter, points_per_frame=points_per_frame)
    return ServerConfig(
        host="127.0.0.1", port=0, grace_s=2.0, log_level=log_level, log_format="text",
        limits=embedded_limits(max_sessions), workers=WorkersConfig(workers=workers),
        model=ModelSettings(weights=weights), segmenter=segmenter, metrics=MetricsConfig(port=-1),
    )


def embedded_limits(max_sessions: int) -> LimitsConfig:
    """Limits under which the embedded server's maps fit in half this machine's memory
    together (it shares the machine with its client): ``max_points_total`` for that, and
    each session's share of it as its ``max_points_per_session``."""
    total = max(physical_memory_bytes() // 2 // EMBEDDED_BYTES_PER_POINT, max_sessions)
    per_session = min(LimitsConfig.max_points_per_session, total // max_sessions)
    return LimitsConfig(max_sessions=max_sessions, max_points_per_session=per_session,
                        max_points_total=total)


async def serve(config: ServerConfig, ready: Callable[[int], None],
                stop: Callable[[], Awaitable[Any]]) -> None:
    """Serve ``config``: ``ready(port)`` once it listens, until ``stop()`` returns."""
    from fapc.server.app import create_server

    server, port = await create_server(config)
    ready(port)
    await stop()
    await server.stop(config.grace_s)


@dataclass
class EmbeddedServer:
    """A started server (context manager); ``target`` is "127.0.0.1:PORT"."""

    config: ServerConfig = field(default_factory=embedded_config)
    mode: Literal["thread", "process"] = "thread"  # see the module docstring
    start_timeout_s: float = 300.0  # model loading included
    port: int = 0
    start_s: float = 0.0  # seconds from start() to serving (model load included)
    pid: int | None = None  # the server's process (mode "process"; benchmarks read its CPU)
    _stop: Callable[[], None] = field(default_factory=lambda: _nothing, init=False,
                                      repr=False)  # stops what start() started

    def __post_init__(self) -> None:
        if self.mode not in ("thread", "process"):
            raise ValueError(f"mode must be one of ('thread', 'process'), got {self.mode!r}")

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def __enter__(self) -> EmbeddedServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> EmbeddedServer:
        t0 = time.perf_counter()
        (self._start_thread if self.mode == "thread" else self._start_process)()
        self.start_s = time.perf_counter() - t0
        return self

    def stop(self) -> None:
        """Stop the server (harmless when it is not running)."""
        stop, self._stop = self._stop, _nothing
        stop()

    def _start_thread(self) -> None:
        logging.getLogger("fapc.server").setLevel(self.config.log_level)
        loop = asyncio.new_event_loop()
        stopping, ready = asyncio.Event(), threading.Event()
        failure: list[BaseException] = []

        def main() -> None:
            try:
                loop.run_until_complete(serve(self.config, self._listening(ready.set),
                                              stopping.wait))
            except BaseException as e:  # reported to the thread that waits in start()
                failure.append(e)
            finally:
                ready.set()
                loop.close()

        thread = threading.Thread(target=main, name="fapc-embedded", daemon=True)
        thread.start()

        def stop() -> None:
            with contextlib.suppress(RuntimeError):  # the loop already closed
                loop.call_soon_threadsafe(stopping.set)
            thread.join(self.config.grace_s + 10.0)

        self._stop = stop
        if not ready.wait(self.start_timeout_s):
            raise TimeoutError(f"embedded server not ready after {self.start_timeout_s} s")
        if failure:
            raise RuntimeError(f"embedded server failed to start: {failure[0]}") from failure[0]

    def _listening(self, then: Callable[[], None]) -> Callable[[int], None]:
        def ready(port: int) -> None:
            self.port = port
            then()

        return ready

    def _start_process(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        process = ctx.Process(target=_process_main, args=(self.config, child),
                              name="fapc-embedded", daemon=True)
        process.start()
        self.pid = process.pid
        child.close()
        self._stop = lambda: _stop_process(process, parent, self.config.grace_s)
        if not parent.poll(self.start_timeout_s):
            self.stop()
            raise TimeoutError(f"embedded server not ready after {self.start_timeout_s} s")
        try:
            kind, value = parent.recv()
        except EOFError:
            kind, value = "error", f"exited with code {process.exitcode}"
        if kind != "ready":
            self.stop()
            raise RuntimeError(f"embedded server failed to start: {value}")
        self.port = int(value)


def _nothing() -> None:
    pass


def _stop_process(process: Any, conn: Connection, grace_s: float) -> None:
    with contextlib.suppress(BrokenPipeError, OSError):
        conn.send("stop")
    process.join(grace_s + 10.0)
    if process.is_alive():
        process.terminate()
        process.join(5.0)
    conn.close()


def _process_main(config: ServerConfig, conn: Connection) -> None:
    """The subprocess: serve until the parent says stop (or goes away)."""
    logging.basicConfig(level=config.log_level, format="%(levelname)s %(name)s: %(message)s")

    async def parent_says_stop() -> None:
        def wait() -> None:  # a message, or the parent closed the pipe or died
            with contextlib.suppress(EOFError, OSError):
                conn.recv()

        await asyncio.get_running_loop().run_in_executor(None, wait)

    try:
        asyncio.run(serve(config, lambda port: conn.send(("ready", port)), parent_says_stop))
    except Exception as e:
        with contextlib.suppress(BrokenPipeError, OSError):
            conn.send(("error", f"{type(e).__name__}: {e}"))
