"""Building, running and stopping a server: ``create_server(config) -> (server, port)``.

::

    server, port = await create_server(ServerConfig(port=0))   # started, model loaded
    ...
    await server.stop()            # drain: NOT_SERVING, streams end, grace for in-flight

``asyncio.run(serve(config))`` runs one until SIGTERM/SIGINT. The standard
``grpc.health.v1`` service reports NOT_SERVING while the model loads and while the
server drains; server reflection lists every service.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from fapc.model import (
    DEFAULT_WEIGHTS,
    FAPCNet,
    ModelConfig,
    load_default_model,
    load_weights,
    resolve_device,
)
from fapc.server import auth, guards, tls
from fapc.server.config import ModelSettings, ServerConfig
from fapc.server.errors import StartupError
from fapc.server.service import SERVICE_NAME, SegmentationServicer
from fapc.server.warmup import warm_up
from fapc.v1 import service_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

UNTRAINED = "untrained"


def load_model(settings: ModelSettings) -> tuple[FAPCNet, str]:
    """The shared network and its name: shipped weights, a weights file, or ``untrained``
    (a seeded random light network: real computation, meaningless labels, for tests and
    service benchmarks)."""
    if settings.weights == UNTRAINED:
        torch.manual_seed(settings.seed)
        model = FAPCNet(ModelConfig.light()).to(resolve_device(settings.device)).eval()
        model.use_runtime(settings.runtime)
        return model, UNTRAINED
    if settings.weights:
        return (load_weights(settings.weights, settings.device, settings.runtime),
                Path(settings.weights).stem)
    return load_default_model(settings.device, settings.runtime), DEFAULT_WEIGHTS.stem


def server_options(config: ServerConfig) -> list[tuple[str, Any]]:
    """Message size and keepalive (matching the client's channel_options): idle connections
    are pinged every 60 s, so a vanished client's stream is cancelled within ~80 s; client
    pings are accepted every 20 s or slower."""
    size = config.limits.max_message_bytes
    return [
        ("grpc.max_send_message_length", size),
        ("grpc.max_receive_message_length", size),
        ("grpc.keepalive_time_ms", 60_000),
        ("grpc.keepalive_timeout_ms", 20_000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_recv_ping_interval_without_data_ms", 20_000),
        ("grpc.http2.max_ping_strikes", 0),
    ]


@contextlib.contextmanager
def _starting(setting: str, doing: str = "", hint: str = "",
              errors: tuple[type[Exception], ...] = (OSError, ValueError)) -> Iterator[None]:
    """Turn the step's ``errors`` into a StartupError ``"{setting}: {doing}: {error}{hint}"``
    (the error's text alone where it names the setting already)."""
    try:
        yield
    except StartupError:
        raise
    except errors as error:
        log.debug("start-up step failed", extra={"setting": setting}, exc_info=True)
        text = str(error) or type(error).__name__
        if doing:
            text = f"{doing}: {text}"
        if not text.startswith(setting):
            text = f"{setting}: {text}"
        raise StartupError(f"{text}{hint}") from error


def _store_setting(config: ServerConfig) -> str:
    """The setting that says where the snapshot store is (named when it fails)."""
    return {"dir": "snapshots.path", "redis": "snapshots.redis_url"}.get(
        config.snapshots.store, "snapshots.store")


def _load_model_checked(settings: ModelSettings) -> tuple[FAPCNet, str]:
    """:func:`load_model`, a failure a StartupError naming model.device or model.weights."""
    with _starting("model.device", hint=" (see --device: auto, cpu, cuda, cuda:N)",
                   errors=(RuntimeError, ValueError)):
        resolve_device(settings.device)
    try:
        return load_model(settings)
    except Exception as e:  # torch.load of a file that is not weights: KeyError, pickle ...
        log.debug("start-up step failed", extra={"setting": "model.weights"}, exc_info=True)
        what = f"{settings.weights!r}" if settings.weights else "the shipped weights"
        why = str(e) if isinstance(e, OSError | ValueError) else f"{type(e).__name__}: {e}"
        raise StartupError(f"model.weights: cannot load {what}: {why} (see --weights; "
                           "'untrained' runs a random network)") from e


class FapcServer:
    """A running FAPC server: the grpc.aio server, the servicer, health and metrics.
    Construction reads the principals and TLS files and binds the port, or raises
    :class:`StartupError` naming the setting and leaves nothing behind."""

    def __init__(self, config: ServerConfig):
        self.config = config
        with _starting("auth.principals_file"):
            interceptors = [*auth.server_interceptors(config.auth), guards.WireGuard()]
        with _starting("tls"):
            self.tls = tls.server_credentials(config.tls)  # None: plaintext
        self.grpc = grpc.aio.server(options=server_options(config), interceptors=interceptors)
        threads = torch.get_num_threads()  # the servicer sets it, then opens the store
        try:
            with _starting(_store_setting(config)):  # a "dir" store makes its folder
                self.servicer = SegmentationServicer(config)
        except StartupError:
            torch.set_num_threads(threads)
            raise
        if self.tls is not None:
            self.servicer.metrics.watch_certificate(self.tls)
        self.health = health.aio.HealthServicer()
        pb_grpc.add_SegmentationServiceServicer_to_server(self.servicer, self.grpc)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc)
        names = (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
                 reflection.SERVICE_NAME)
        reflection.enable_server_reflection(names, self.grpc)
        try:
            with _starting("port"):
                self.port = tls.add_port(self.grpc, f"{config.host}:{config.port}",
                                         self.tls and self.tls.credentials())
        except StartupError:
            self.servicer.shutdown()
            raise
        self._tasks: list[asyncio.Task] = []  # reaper, attached-stream check, TLS files

    async def _set_health(self, status: int) -> None:
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def start(self, model: FAPCNet | None = None, model_name: str = "") -> None:
        """Listen (health NOT_SERVING), load the model and warm up off the loop (calls
        meanwhile: UNAVAILABLE), then SERVING: the first frame is served at full speed."""
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        await self.grpc.start()
        try:
            if model is None:
                model, model_name = await asyncio.to_thread(_load_model_checked,
                                                            self.config.model)
            wait_ms = self.config.model.batch_wait_ms
            model.use_batching(self.servicer.workers if wait_ms > 0 else 1, wait_ms)
            with _starting("model", "warm-up failed", errors=(RuntimeError, ValueError)):
                row_bytes = await asyncio.to_thread(warm_up, model, self.config)
            if self.servicer.snapshots is not None:  # an unreachable store fails the start
                with _starting(_store_setting(self.config)):
                    await asyncio.to_thread(self.servicer.snapshots.check)
            self.servicer.load(model, model_name or "custom", row_bytes)
            metrics = self.config.metrics
            with _starting("metrics.port", f"cannot listen on {metrics.host}:{metrics.port}"):
                self.servicer.metrics.serve_http(metrics.host, metrics.port)
        except BaseException:
            await self.grpc.stop(0)  # do not leave a port open that can never serve
            self.servicer.shutdown()
            raise
        reap_s = min(5.0, self.config.limits.idle_timeout_s / 4)
        self._tasks.append(asyncio.create_task(
            _every(reap_s, self.servicer.expire_idle, "idle reaper")))
        if self.tls is not None and self.tls.check_every_s > 0:  # renewals, expiry warnings
            self._tasks.append(asyncio.create_task(_every(
                self.tls.check_every_s, lambda: asyncio.to_thread(self.tls.poll),
                "TLS file check")))
        if self.servicer.snapshots is not None and self.config.snapshots.fence_check_s > 0:
            self._tasks.append(asyncio.create_task(_every(
                self.config.snapshots.fence_check_s, self.servicer.check_streams,
                "attached-stream fence check")))
        await self._set_health(health_pb2.HealthCheckResponse.SERVING)
        log.info("server ready", extra={"port": self.port, "model": model_name,
                                        "device": self.servicer.device,
                                        "runtime": model.runtime,
                                        "batch_wait_ms": self.config.model.batch_wait_ms,
                                        "workers": self.servicer.workers,
                                        "torch_threads": self.servicer.torch_threads})

    @property
    def metrics_port(self) -> int | None:
        return self.servicer.metrics.http_port

    async def stop(self, grace: float | None = None) -> None:
        """Drain: NOT_SERVING, no new sessions or streams, streams end after their frame
        in progress (UNAVAILABLE); then stop, cancelling what remains after ``grace``."""
        grace = self.config.grace_s if grace is None else grace
        deadline = time.monotonic() + grace  # the whole stop, a hung store included
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        await self.servicer.drain(grace)  # streams end, open sessions are snapshotted
        for task in self._tasks:
            task.cancel()
        await self.grpc.stop(max(0.0, deadline - time.monotonic()))
        self.servicer.shutdown()
        log.info("server stopped", extra={"port": self.port})


async def create_server(
    config: ServerConfig, *, model: FAPCNet | None = None, model_name: str = ""
) -> tuple[FapcServer, int]:
    """A started server and its port (``config.port = 0`` picks a free one). ``model``:
    share a loaded network (``None``: load ``config.model``). :class:`StartupError` naming
    the setting when a file, a port, the store or the model cannot be used; nothing is left
    listening then."""
    server = FapcServer(config)
    await server.start(model, model_name)
    return server, server.port


async def serve(config: ServerConfig) -> None:
    """Run a server until SIGTERM or SIGINT, then drain and stop within ``grace_s``."""
    server, _port = await create_server(config)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    log.info("signal received: draining", extra={"grace_s": config.grace_s})
    await server.stop()


async def _every(period_s: float, job: Callable[[], Awaitable[object]], what: str) -> None:
    """Run ``job`` every ``period_s`` until cancelled; a failure is logged, not fatal."""
    while True:
        await asyncio.sleep(period_s)
        try:
            await job()
        except Exception:
            log.exception("%s failed", what)
