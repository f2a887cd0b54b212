"""The server's configuration: typed sections, their defaults and the rules they keep.

How a :class:`ServerConfig` is read from YAML, the environment and flags is
:mod:`fapc.server.config_load`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields
from typing import Any

from fapc.model.runtime import RUNTIMES
from fapc.pipeline.types import FEATURE_DTYPES, NEIGHBOURHOODS, PIXEL_SAMPLINGS, RENDERS

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
MAX_MESSAGE_BYTES = 2**31 - 1  # gRPC's message size options are C ints


def physical_memory_bytes() -> int:
    """This machine's memory, what the map limits are weighed against."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _require_finite(section: Any, prefix: str) -> None:
    """``ValueError`` naming the first float field of ``section`` that is NaN or infinite.

    NaN passes every range check (``nan < 0`` and ``nan <= 0`` are both False), and no
    setting here has a use for infinity (0 is "off" or "never" where there is one).
    """
    for f in fields(section):
        value = getattr(section, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{prefix}{f.name} must be a finite number, got {value}")


@dataclass(frozen=True)
class LimitsConfig:
    """What one client may ask of the server."""

    max_sessions: int = 16  # open sessions at most; more: RESOURCE_EXHAUSTED
    max_message_bytes: int = 16 * 1024 * 1024  # one gRPC message at most, either way
    idle_timeout_s: float = 300.0  # a session without frames/streams/GetMap this long closes
    max_points_per_session: int = 5_000_000  # per-session point budget (map size cap)
    # the points all open sessions may hold together: each session holds room for its
    # SessionConfig.max_points from its creation (or resume) on; 0 = no server-wide bound
    max_points_total: int = 0
    max_points_per_frame: int = 16384  # SessionConfig.points_per_frame at most
    max_queued_frames: int = 4  # backlog "all": frames queued before flow control holds
    # a session's camera width x height at most, pixels: what one frame may take to decode
    # (images are checked against it first); 1920 x 1440 by default
    max_frame_pixels: int = 1920 * 1440
    max_observers_per_session: int = 8  # WatchSession calls on one session at most (0: none)
    max_observers: int = 64  # WatchSession calls on the server at most (0: none)


@dataclass(frozen=True)
class WorkersConfig:
    """How the CPU-bound frame steps share the machine."""

    workers: int = 0  # sessions stepped in parallel (thread pool); 0 = one per CPU core
    torch_threads: int = 0  # torch intra-op threads; 0 = max(1, cores // workers)


@dataclass(frozen=True)
class ModelSettings:
    """Which network the sessions share."""

    weights: str = ""  # "" = the shipped weights; a path = that file; "untrained" = random
    device: str = "auto"  # "auto" (CUDA if present), "cpu", "cuda", "cuda:1", ...
    seed: int = 0  # torch seed of the "untrained" network (tests, service benchmarks)
    # where the 2D encoder runs: "auto" (ONNX Runtime on CPU for the light encoder, else
    # torch), "torch", "onnxruntime" or "openvino"; torch where the one named cannot run
    # (CUDA, package missing): docs/model.md, "The encoder's runtime"
    runtime: str = "auto"

    def __post_init__(self) -> None:
        if self.runtime not in RUNTIMES:
            raise ValueError(f"model.runtime must be one of {RUNTIMES}, got {self.runtime!r}")


@dataclass(frozen=True)
class SegmenterDefaults:
    """Per-session pipeline settings when a SessionConfig leaves them 0."""

    points_per_frame: int = 4096  # depth pixels sampled per frame
    min_depth: float = 0.1  # metres
    max_depth: float = 10.0  # metres
    neighbourhood: str = "octree"  # "octree" (paper) or "euclidean"
    feature_dtype: str = "float16"  # per-point feature storage
    # label images: "surface" (each pixel lifted to 3D takes the vote of its nearest map
    # points; ~5x the cost) or "splat" (z-buffer and fill in the image), docs/model.md
    label_render: str = "surface"
    # a sampled pixel's 2D feature: "depth" (bilinear weighted by depth agreement; +0.003
    # 2D mIoU on the selection set) or "bilinear", docs/model.md
    pixel_sampling: str = "depth"

    def __post_init__(self) -> None:
        _require_finite(self, "segmenter.")
        for name, allowed in (("neighbourhood", NEIGHBOURHOODS),
                              ("feature_dtype", FEATURE_DTYPES), ("label_render", RENDERS),
                              ("pixel_sampling", PIXEL_SAMPLINGS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"segmenter.{name} must be one of {allowed}, got "
                                 f"{getattr(self, name)!r}")
        if self.points_per_frame < 1:
            raise ValueError(f"segmenter.points_per_frame must be >= 1, got "
                             f"{self.points_per_frame}")
        if not 0 <= self.min_depth < self.max_depth:
            raise ValueError(f"segmenter.min_depth and max_depth: need 0 <= min_depth < "
                             f"max_depth, got {self.min_depth:g} and {self.max_depth:g}")


@dataclass(frozen=True)
class MetricsConfig:
    """The Prometheus endpoint."""

    port: int = 9464  # HTTP port of /metrics; 0 = a free port; -1 = no endpoint
    host: str = "0.0.0.0"  # address it listens on

    def __post_init__(self) -> None:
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
    reload_check_s: float = 10.0

    def __post_init__(self) -> None:
        _require_finite(self, "tls.")
        if self.reload_check_s < 0:
            raise ValueError(f"tls.reload_check_s must be >= 0, got {self.reload_check_s}")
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
    max_sessions: int = 0  # open sessions per principal
    max_fps: float = 0.0  # frames/s over all of a principal's streams (token bucket)
    burst_s: float = 2.0  # seconds of max_fps a principal may send at once
    max_message_bytes: int = 0  # one request of a principal at most

    def __post_init__(self) -> None:
        _require_finite(self, "auth.")
        for name in ("max_sessions", "max_fps", "max_message_bytes"):
            if getattr(self, name) < 0:
                raise ValueError(f"auth.{name} must be >= 0, got {getattr(self, name)}")
        if self.burst_s <= 0:
            raise ValueError(f"auth.burst_s must be > 0, got {self.burst_s}")

    @property
    def enabled(self) -> bool:
        return bool(self.principals_file) or self.cert_principals


@dataclass(frozen=True)
class SnapshotConfig:
    """Session snapshots (docs/sessions.md): the store the replicas share, and when."""

    store: str = ""  # "" = none (sessions die with the server), "dir" or "redis"
    path: str = "fapc-snapshots"  # store "dir": the folder (one host, or a shared volume)
    redis_url: str = "redis://localhost:6379/0"  # store "redis": the server
    redis_prefix: str = "fapc:snapshot:"  # store "redis": key prefix (one key per session)
    ttl_s: float = 0.0  # store "redis": a snapshot expires this long after written; 0 = never
    every_frames: int = 30  # a snapshot after the 1st frame, then each Nth; 0: not by count
    every_s: float = 0.0  # ... or once this many seconds passed since its last; 0 = not by time
    keep_on_close: bool = False  # CloseSession writes a final snapshot (resumable) instead
    # of deleting the session's; idle expiry and drain always write one
    # check the epochs of the sessions streaming here this often (one store request for
    # all) and end the streams of those another replica claimed since; 0 = only at the
    # next write or read
    fence_check_s: float = 2.0

    def __post_init__(self) -> None:
        _require_finite(self, "snapshots.")
        if self.store not in ("", "dir", "redis"):
            raise ValueError(f"snapshots.store must be '', 'dir' or 'redis', got {self.store!r}")
        for name in ("every_frames", "every_s", "ttl_s", "fence_check_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"snapshots.{name} must be >= 0, got {getattr(self, name)}")
        if self.store == "dir" and not self.path:
            raise ValueError("snapshots.path: required with store 'dir'")


@dataclass(frozen=True)
class ServerConfig:
    """Everything ``fapc-server`` reads."""

    host: str = "[::]"  # gRPC listen address
    port: int = 50051  # gRPC port; 0 = a free port (tests)
    grace_s: float = 10.0  # shutdown: seconds in-flight frames get to finish
    log_level: str = "INFO"  # DEBUG, INFO, WARNING, ERROR
    log_format: str = "json"  # "json" (one object a line) or "text"
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    workers: WorkersConfig = field(default_factory=WorkersConfig)
    model: ModelSettings = field(default_factory=ModelSettings)
    segmenter: SegmenterDefaults = field(default_factory=SegmenterDefaults)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    snapshots: SnapshotConfig = field(default_factory=SnapshotConfig)
    tls: TlsConfig = field(default_factory=TlsConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)

    def __post_init__(self) -> None:
        _require_finite(self, "")
        _check_limits(self.limits)
        if self.workers.workers < 0 or self.workers.torch_threads < 0:
            raise ValueError("workers.workers and workers.torch_threads must be >= 0")
        if self.log_level.upper() not in LOG_LEVELS:
            raise ValueError(f"log_level must be one of {', '.join(LOG_LEVELS)}, got "
                             f"{self.log_level!r}")
        if self.log_format not in ("json", "text"):
            raise ValueError(f"log_format must be 'json' or 'text', got {self.log_format!r}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {self.port}")
        if self.grace_s < 0:
            raise ValueError(f"grace_s must be >= 0, got {self.grace_s}")
        _check_across_sections(self)

    def pool_sizes(self, cores: int | None = None) -> tuple[int, int]:
        """(workers, torch threads per worker), so workers x threads <= cores."""
        cores = cores or os.cpu_count() or 1
        workers = self.workers.workers or cores
        threads = self.workers.torch_threads or max(1, cores // workers)
        return workers, threads


def _check_limits(lim: LimitsConfig) -> None:
    _require_finite(lim, "limits.")
    for name in ("max_sessions", "max_message_bytes", "max_points_per_session",
                 "max_points_per_frame", "max_queued_frames", "max_frame_pixels"):
        if getattr(lim, name) < 1:
            raise ValueError(f"limits.{name} must be >= 1, got {getattr(lim, name)}")
    if lim.max_message_bytes > MAX_MESSAGE_BYTES:
        raise ValueError(f"limits.max_message_bytes must be at most {MAX_MESSAGE_BYTES} "
                         f"(2 GiB - 1, gRPC's limit), got {lim.max_message_bytes}")
    if lim.idle_timeout_s <= 0:
        raise ValueError(f"limits.idle_timeout_s must be > 0, got {lim.idle_timeout_s}")
    for name in ("max_observers_per_session", "max_observers"):
        if getattr(lim, name) < 0:
            raise ValueError(f"limits.{name} must be >= 0 (0: no observers), got "
                             f"{getattr(lim, name)}")
    if lim.max_points_total < 0:
        raise ValueError(f"limits.max_points_total must be >= 0 (0: no bound), got "
                         f"{lim.max_points_total}")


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
    if config.auth.cert_principals and not config.tls.client_ca_file:
        # without mTLS no call carries a verified certificate: none could ever authenticate
        raise ValueError("auth.cert_principals: needs tls.client_ca_file (only a client "
                         "certificate verified against it names a principal)")
