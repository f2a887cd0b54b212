"""The server's configuration: typed sections, their defaults and the rules they keep.

Every section is checked against its field types (:func:`fapc.config.check`: choices,
ranges, finite numbers); how a :class:`ServerConfig` is read from YAML, the environment
and flags is :mod:`fapc.server.config_load`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Annotated, Literal

from fapc.config import Between, Count, NonNegative, Port, Positive, PositiveInt, check
from fapc.pipeline.types import SegmenterConfig

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
MAX_MESSAGE_BYTES = 2**31 - 1  # gRPC's message size options are C ints
# fapc.model.runtime.RUNTIMES, spelled here: importing fapc.model loads torch
Runtime = Literal["auto", "torch", "onnxruntime", "openvino"]
# SegmenterConfig fields each session sets from its SessionConfig (or the model's device)
PER_SESSION = ("intrinsics", "max_points", "camera_axes", "world_up", "floor_height", "device")


def physical_memory_bytes() -> int:
    """This machine's memory, what the map limits are weighed against."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


@dataclass(frozen=True)
class LimitsConfig:
    """What one client may ask of the server."""

    max_sessions: PositiveInt = 16  # open sessions at most; more: RESOURCE_EXHAUSTED
    # one gRPC message at most, either way (at most 2 GiB - 1, gRPC's limit)
    max_message_bytes: Annotated[int, Between(1), Between(high=MAX_MESSAGE_BYTES)] = 16 * 2**20
    idle_timeout_s: Positive = 300.0  # a session without frames/streams/GetMap this long closes
    max_points_per_session: PositiveInt = 5_000_000  # per-session point budget (map size cap)
    # the points all open sessions may hold together: each session holds room for its
    # SessionConfig.max_points from its creation (or resume) on; 0 = no server-wide bound
    max_points_total: Count = 0
    max_points_per_frame: PositiveInt = 16384  # SessionConfig.points_per_frame at most
    max_queued_frames: PositiveInt = 4  # backlog "all": frames queued before flow control holds
    # a session's camera width x height at most, pixels: what one frame may take to decode
    # (images are checked against it first); 1920 x 1440 by default
    max_frame_pixels: PositiveInt = 1920 * 1440
    max_observers_per_session: Count = 8  # WatchSession calls on one session at most (0: none)
    max_observers: Count = 64  # WatchSession calls on the server at most (0: none)

    def __post_init__(self) -> None:
        check(self, "limits.")


@dataclass(frozen=True)
class WorkersConfig:
    """How the CPU-bound frame steps share the machine."""

    workers: Count = 0  # sessions stepped in parallel (thread pool); 0 = one per CPU core
    torch_threads: Count = 0  # torch intra-op threads; 0 = max(1, cores // workers)

    def __post_init__(self) -> None:
        check(self, "workers.")


@dataclass(frozen=True)
class ModelSettings:
    """Which network the sessions share."""

    weights: str = ""  # "" = the shipped weights; a path = that file; "untrained" = random
    device: str = "auto"  # "auto" (CUDA if present), "cpu", "cuda", "cuda:1", ...
    seed: int = 0  # torch seed of the "untrained" network (tests, service benchmarks)
    # where the 2D encoder runs: "auto" (ONNX Runtime on CPU for the light encoder, else
    # torch), "torch", "onnxruntime" or "openvino"; torch where the one named cannot run
    # (CUDA, package missing): docs/model.md, "The encoder's runtime"
    runtime: Runtime = "auto"
    # 0 = off; > 0: frames of several sessions that reach the 2D encoder together run as one
    # batch of up to workers frames, the first waiting at most this long (ms) for company
    # (fapc/model/batching.py; pays on a GPU: docs/model.md, "Batching across sessions")
    batch_wait_ms: NonNegative = 0.0

    def __post_init__(self) -> None:
        check(self, "model.")


@dataclass(frozen=True)
class MetricsConfig:
    """The Prometheus endpoint."""

    port: int = 9464  # HTTP port of /metrics; 0 = a free port; -1 = no endpoint
    host: str = "0.0.0.0"  # address it listens on

    def __post_init__(self) -> None:
        check(self, "metrics.")
        if not -1 <= self.port <= 65535:
            raise ValueError(f"metrics.port must be in 0..65535, or -1 (off), got {self.port}")


@dataclass(frozen=True)
class TlsConfig:
    """TLS of the gRPC port (docs/security.md); no certificate = plaintext."""

    cert_file: str = ""  # PEM server certificate chain; "" = plaintext
    key_file: str = ""  # PEM private key of cert_file
    # PEM CA bundle; set = every client must present a certificate it signed (mTLS).
    # (gRPC Python cannot ask for an optional client certificate: it is all or nothing.)
    client_ca_file: str = ""
    # seconds between looks at the files (a timer, whether or not clients connect); changed
    # files are re-read and served to new connections without a restart. 0 = read at start
    # only
    reload_check_s: NonNegative = 10.0

    def __post_init__(self) -> None:
        check(self, "tls.")
        if bool(self.cert_file) != bool(self.key_file):
            raise ValueError("tls.cert_file and tls.key_file: set both or neither")
        if self.client_ca_file and not self.cert_file:
            raise ValueError("tls.client_ca_file: needs tls.cert_file (mTLS is on top of TLS)")

    @property
    def enabled(self) -> bool:
        return bool(self.cert_file)


@dataclass(frozen=True)
class AuthConfig:
    """Who may call (bearer tokens or client certificates) and per-principal limits.

    Defaults of the per-principal limits; a principal in ``principals_file`` may set its
    own. 0 = no per-principal limit (the server-wide ``limits`` still apply).
    """

    principals_file: str = ""  # YAML of principals (token sha256, cert names, limits)
    cert_principals: bool = False  # mTLS: a verified client cert's CN is its principal
    max_sessions: Count = 0  # open sessions per principal
    max_fps: NonNegative = 0.0  # frames/s over all of a principal's streams (token bucket)
    burst_s: Positive = 2.0  # seconds of max_fps a principal may send at once
    max_message_bytes: Count = 0  # one request of a principal at most

    def __post_init__(self) -> None:
        check(self, "auth.")

    @property
    def enabled(self) -> bool:
        return bool(self.principals_file) or self.cert_principals


@dataclass(frozen=True)
class SnapshotConfig:
    """Session snapshots (docs/sessions.md): the store the replicas share, and when."""

    store: Literal["", "dir", "redis"] = ""  # "" = none (sessions die with the server)
    path: str = "fapc-snapshots"  # store "dir": the folder (one host, or a shared volume)
    redis_url: str = "redis://localhost:6379/0"  # store "redis": the server
    redis_prefix: str = "fapc:snapshot:"  # store "redis": key prefix (one key per session)
    ttl_s: NonNegative = 0.0  # store "redis": a snapshot expires this long after written; 0: never
    every_frames: Count = 30  # a snapshot after the 1st frame, then each Nth; 0: not by count
    every_s: NonNegative = 0.0  # ... or once this many seconds passed since its last; 0: never
    keep_on_close: bool = False  # CloseSession writes a final snapshot (resumable) instead
    # of deleting the session's; idle expiry and drain always write one
    # check the epochs of the sessions streaming here this often (one store request for
    # all) and end the streams of those another replica claimed since; 0 = only at the
    # next write or read
    fence_check_s: NonNegative = 2.0

    def __post_init__(self) -> None:
        check(self, "snapshots.")
        if self.store == "dir" and not self.path:
            raise ValueError("snapshots.path: required with store 'dir'")


@dataclass(frozen=True)
class ServerConfig:
    """Everything ``fapc-server`` reads."""

    host: str = "[::]"  # gRPC listen address
    port: Port = 50051  # gRPC port; 0 = a free port (tests)
    grace_s: NonNegative = 10.0  # shutdown: seconds in-flight frames get to finish
    log_level: str = "INFO"  # DEBUG, INFO, WARNING, ERROR (any case)
    log_format: Literal["json", "text"] = "json"  # "json" (one object a line) or "text"
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    workers: WorkersConfig = field(default_factory=WorkersConfig)
    model: ModelSettings = field(default_factory=ModelSettings)
    # the sessions' segmenter settings, each session's SessionConfig over them (0 there =
    # these); PER_SESSION fields come from the session only
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    snapshots: SnapshotConfig = field(default_factory=SnapshotConfig)
    tls: TlsConfig = field(default_factory=TlsConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)

    def __post_init__(self) -> None:
        check(self)
        if self.log_level.upper() not in LOG_LEVELS:
            raise ValueError(f"log_level must be one of {', '.join(LOG_LEVELS)}, got "
                             f"{self.log_level!r}")
        _check_across_sections(self)

    def pool_sizes(self, cores: int | None = None) -> tuple[int, int]:
        """(workers, torch threads per worker), so workers x threads <= cores."""
        cores = cores or os.cpu_count() or 1
        workers = self.workers.workers or cores
        threads = self.workers.torch_threads or max(1, cores // workers)
        return workers, threads


def _check_across_sections(config: ServerConfig) -> None:
    """The rules that tie two sections: each would otherwise fail later, and elsewhere."""
    lim, snap, seg = config.limits, config.snapshots, config.segmenter
    if snap.store == "redis" and 0 < snap.ttl_s <= lim.idle_timeout_s:
        # an idle session writes nothing until it expires: its ownership record would
        # be gone by then, and its final snapshot refused as if closed elsewhere
        raise ValueError(f"snapshots.ttl_s ({snap.ttl_s:g}) must be above "
                         f"limits.idle_timeout_s ({lim.idle_timeout_s:g}), or 0 (never)")
    if snap.store == "redis" and snap.ttl_s > 0 and snap.every_frames == 0 \
            and not 0 < snap.every_s < snap.ttl_s:
        # a streaming session would not be written for longer than its epoch lives: its
        # record expires under it, and the drain's snapshot is refused, the session lost
        raise ValueError(f"snapshots.ttl_s ({snap.ttl_s:g}) needs snapshots while a stream "
                         f"runs: snapshots.every_frames > 0, or snapshots.every_s below "
                         f"ttl_s (got every_frames 0, every_s {snap.every_s:g})")
    if seg.points_per_frame > lim.max_points_per_frame:
        # every CreateSession leaving points_per_frame 0 would fail, blaming the client
        raise ValueError(f"segmenter.points_per_frame ({seg.points_per_frame}) must be at "
                         f"most limits.max_points_per_frame ({lim.max_points_per_frame})")
    for name in PER_SESSION:  # each session's own: a server setting would be overruled
        if getattr(seg, name) != getattr(SegmenterConfig(), name):
            raise ValueError(f"segmenter.{name}: set by each session (SessionConfig) or the "
                             f"model (model.device), not here")
    if config.auth.cert_principals and not config.tls.client_ca_file:
        # without mTLS no call carries a verified certificate: none could ever authenticate
        raise ValueError("auth.cert_principals: needs tls.client_ca_file (only a client "
                         "certificate verified against it names a principal)")
