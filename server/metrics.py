"""Prometheus metrics of one server (its own registry, so tests can run several)."""

from __future__ import annotations

import logging
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from fapc.server.tls import ReloadingCredentials

log = logging.getLogger(__name__)

# milliseconds-scale stages of a 2-core CPU up to slow GPU-less paper-size models, in seconds
_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    """Frames, per-stage latency, sessions, map points, dropped frames, errors by code."""

    def __init__(self, sessions: Callable[[], int], map_points: Callable[[], int]):
        self.registry = CollectorRegistry()
        r = self.registry
        self.frames = Counter("fapc_frames", "Frames answered, by status", ["status"], registry=r)
        self.stage_seconds = Histogram(
            "fapc_stage_seconds", "Server time per frame stage", ["stage"], buckets=_BUCKETS,
            registry=r,
        )
        self.dropped = Counter("fapc_frames_dropped", "Frames dropped (backlog latest)",
                               registry=r)
        self.errors = Counter("fapc_errors", "Calls or frames answered with an error status",
                              ["method", "code"], registry=r)
        self.sessions_created = Counter("fapc_sessions_created", "Sessions created", registry=r)
        self.sessions_closed = Counter("fapc_sessions_closed", "Sessions closed, by reason",
                                       ["reason"], registry=r)
        self.snapshots = Counter("fapc_snapshots", "Session snapshots, by why and result",
                                 ["why", "result"], registry=r)
        self.snapshot_seconds = Histogram("fapc_snapshot_seconds",
                                          "Taking and writing one session snapshot",
                                          buckets=_BUCKETS, registry=r)
        self.snapshots_fenced = Counter(
            "fapc_snapshots_fenced", "Sessions dropped here because another replica "
            "claimed them since (a refused snapshot write or delete, or an epoch check), "
            "by why",
            ["why"], registry=r)
        self.sessions_resumed = Counter("fapc_sessions_resumed",
                                        "Sessions restored from a snapshot", registry=r)
        Gauge("fapc_sessions", "Open sessions", registry=r).set_function(sessions)
        Gauge("fapc_map_points", "Map points over all open sessions",
              registry=r).set_function(map_points)
        self.tls_reloads = Counter("fapc_tls_reloads", "Changed TLS files, loaded or refused",
                                   ["result"], registry=r)
        self.http_port: int | None = None
        self._http = None

    def watch_certificate(self, credentials: ReloadingCredentials) -> None:
        """Export when the served certificate expires, and count its reloads."""
        Gauge("fapc_tls_certificate_expiry_timestamp_seconds",
              "notAfter of the served server certificate, Unix seconds",
              registry=self.registry).set_function(lambda: credentials.not_after.timestamp())
        if credentials.config.client_ca_file:  # mTLS: the CAs that sign the clients
            Gauge("fapc_tls_client_ca_expiry_timestamp_seconds",
                  "Earliest notAfter of the client CA bundle's CAs, Unix seconds",
                  registry=self.registry).set_function(
                      lambda: credentials.client_ca_not_after.timestamp())
        for result in ("loaded", "refused"):  # at 0 from the start, so that increase()
            self.tls_reloads.labels(result)  # counts the first: a new series is no increase
        credentials.on_result = lambda result: self.tls_reloads.labels(result).inc()

    def observe_timings(self, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.stage_seconds.labels(stage).observe(ms / 1000.0)

    def serve_http(self, host: str, port: int) -> None:
        """Start the /metrics endpoint on ``port`` (0: a free one, then ``http_port``; -1: off)."""
        if port >= 0:
            self._http, _thread = start_http_server(port, addr=host, registry=self.registry)
            self.http_port = int(self._http.server_port)
            log.info("metrics endpoint up", extra={"metrics_port": self.http_port})

    def stop_http(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
