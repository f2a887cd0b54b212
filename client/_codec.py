"""Typed client-side records and their conversion from/to the ``fapc.v1`` messages."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args

import numpy as np

from fapc.client._errors import FapcError, error_for
from fapc.client.ply import write_ply
from fapc.data.frame import Frame, Intrinsics
from fapc.geometry.frames import WorldInfo
from fapc.v1 import service_pb2 as pb
from fapc.v1 import types_pb2 as tpb
from fapc.wire import (
    DEFAULT_DEPTH_SCALE,
    array_from_pb,
    decode_label_image,
    encode_color,
    encode_depth,
    intrinsics_to_pb,
    pose_to_pb,
    world_from_pb,
)

BACKLOGS = {"all": pb.BACKLOG_POLICY_ALL, "latest": pb.BACKLOG_POLICY_LATEST}
FRAME_ERRORS = {
    "end_stream": pb.FRAME_ERROR_POLICY_END_STREAM,
    "report": pb.FRAME_ERROR_POLICY_REPORT,
}
CAMERA_AXES = {"opencv": tpb.CAMERA_AXES_OPENCV, "opengl": tpb.CAMERA_AXES_OPENGL}
STATUS_NAMES = {
    pb.FRAME_STATUS_PROCESSED: "processed",
    pb.FRAME_STATUS_DROPPED: "dropped",
    pb.FRAME_STATUS_SKIPPED: "skipped",
    pb.FRAME_STATUS_REJECTED: "rejected",
}
ColorEncoding = Literal["jpeg", "png", "raw"]
DepthEncoding = Literal["png", "raw"]
COLOR_ENCODINGS, DEPTH_ENCODINGS = get_args(ColorEncoding), get_args(DepthEncoding)
T = TypeVar("T")


@dataclass(frozen=True)
class FrameResult:
    """The server's answer to one frame, with numpy arrays."""

    frame_index: int  # the frame's index
    timestamp: float  # the frame's timestamp, echoed
    status: str  # "processed", "dropped" (backlog latest), "skipped" (no pose), "rejected"
    point_ids: np.ndarray  # (N,) int64 map ids touched by the frame
    xyz: np.ndarray  # (N, 3) float32, metres, the client's world frame (that of the poses)
    labels: np.ndarray  # (N,) uint8 class index 0..19
    confidence: np.ndarray  # (N,) float32 in [0, 1]
    label_image: np.ndarray | None  # (H, W) uint8 class per pixel, 255 = none; if asked for
    timings_ms: dict[str, float]  # server time per stage (see FrameResult in the proto)
    map_points: int  # map size after the frame
    frames_dropped: int  # frames of the session dropped so far
    error: FapcError | None = None  # why the frame was rejected (frame_errors="report")
    latency_ms: float | None = None  # client-measured: frame handed to gRPC -> result read
    send_lag_ms: float | None = None  # paced streams (fps): how late the frame was handed to
    #   gRPC after its scheduled send time (start + i/fps); latency_ms + send_lag_ms is the
    #   latency from the schedule. None when unpaced or re-sent after a resume
    snapshot_index: int | None = None  # last index the session's latest snapshot covers

    @property
    def num_points(self) -> int:
        return len(self.point_ids)


@dataclass(frozen=True)
class MapData:
    """A session's whole labelled map."""

    xyz: np.ndarray  # (N, 3) float32, metres, the client's world frame (that of the poses)
    color: np.ndarray  # (N, 3) uint8 RGB
    labels: np.ndarray  # (N,) uint8 class index 0..19
    confidence: np.ndarray  # (N,) float32 in [0, 1], the latest streamed value
    observations: np.ndarray  # (N,) int32 frame pixels fused into each point
    frames_observed: np.ndarray | None = None  # (N,) int32 frames that observed each point
    #   (None from a server older than the field)

    @property
    def point_ids(self) -> np.ndarray:
        """(N,) int64 the id of each row: a point's id is its row (FrameResult.point_ids)."""
        return np.arange(len(self.xyz), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.xyz)

    def write_ply(self, path: str | Path) -> Path:
        """Binary PLY with x, y, z, red, green, blue, label, confidence per vertex."""
        return write_ply(path, self.xyz, self.color, self.labels, self.confidence)


@dataclass(frozen=True)
class Limits:
    """The limits a server enforces (``ServerLimits``)."""

    max_sessions: int
    max_message_bytes: int
    idle_timeout_s: float
    max_points_per_session: int
    max_points_per_frame: int
    max_queued_frames: int
    max_points_total: int = 0  # all sessions' maps together; 0 = no bound
    max_frame_pixels: int = 0  # a session's camera width x height at most; 0 = not said
    max_observers_per_session: int = 0  # WatchSession calls on one session at most
    max_observers: int = 0  # WatchSession calls on the server at most


@dataclass(frozen=True)
class Session:
    """An open session as CreateSession returned it."""

    id: str  # the session id
    config: pb.SessionConfig  # the effective config, defaults filled in
    limits: Limits
    last_frame_index: int = -1  # ResumeSession: the state includes frames up to this one
    resumed: bool = False  # ResumeSession restored it from a snapshot

    @property
    def intrinsics(self) -> Intrinsics:
        k = self.config.intrinsics
        return Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height)


@dataclass(frozen=True)
class SessionInfo:
    """A session's counters (``SessionInfo``)."""

    id: str
    name: str
    created_unix: float
    last_active_unix: float
    frames_processed: int
    frames_dropped: int
    frames_rejected: int
    frames_skipped: int
    map_points: int
    last_frame_index: int  # -1 before the first fused frame
    streaming: bool
    memory_bytes: int
    snapshot_index: int | None = None  # last index the latest snapshot covers; None: none
    world: WorldInfo | None = None  # world up and floor, given or estimated; None: closed
    observers: int = 0  # WatchSession calls attached now
    config: pb.SessionConfig | None = None  # the effective config (camera, conventions)


@dataclass(frozen=True)
class ServerInfo:
    """What a server is and how loaded it is (``ServerInfo``)."""

    version: str
    model: str
    device: str
    limits: Limits
    load: dict[str, int] = field(default_factory=dict)  # ServerLoad fields by name
    workers: int = 0
    torch_threads: int = 0
    uptime_s: float = 0.0
    serving: bool = True
    class_names: tuple[str, ...] = ()  # name of each class index (ServerInfo.classes)
    palette: np.ndarray | None = None  # (classes, 3) uint8 RGB the project draws them in


def session_config(
    intrinsics: Intrinsics,
    *,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    points_per_frame: int = 0,
    backlog: str = "all",
    points: bool = True,
    label_image: bool = False,
    frame_errors: str = "end_stream",
    max_points: int = 0,
    min_depth: float = 0.0,
    max_depth: float = 0.0,
    name: str = "",
    model: str = "",
    camera_axes: str = "opencv",
    world_up: tuple[float, float, float] | None = None,
    floor_height: float | None = None,
) -> pb.SessionConfig:
    """The ``SessionConfig`` message; 0 / "" = the server's default (see the proto).

    ``camera_axes`` of the poses ("opencv" or "opengl"), ``world_up`` (a direction in the
    poses' world; None: the server estimates it) and ``floor_height`` (metres along it;
    None: estimated): docs/frames.md says what each source needs."""
    for setting, value, known in (("backlog", backlog, BACKLOGS),
                                  ("frame_errors", frame_errors, FRAME_ERRORS),
                                  ("camera_axes", camera_axes, CAMERA_AXES)):
        if value not in known:
            raise ValueError(f"{setting} must be one of {sorted(known)}, got {value!r}")
    return pb.SessionConfig(
        intrinsics=intrinsics_to_pb(intrinsics),
        depth_scale=depth_scale,
        model=model,
        points_per_frame=points_per_frame,
        backlog=BACKLOGS[backlog],
        results=pb.ResultOptions(points=points, label_image=label_image),
        frame_errors=FRAME_ERRORS[frame_errors],
        max_points=max_points,
        min_depth=min_depth,
        max_depth=max_depth,
        name=name,
        camera_axes=CAMERA_AXES[camera_axes],
        world_up=None if world_up is None else tpb.Vector3(x=world_up[0], y=world_up[1],
                                                          z=world_up[2]),
        floor_height=floor_height,
    )


def frame_request(
    frame: Frame,
    *,
    encoding: str = "jpeg",
    depth_encoding: str = "png",
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    jpeg_quality: int = 90,
    want_label_image: bool = False,
    session_id: str = "",
) -> pb.FrameRequest:
    """Encode a :class:`Frame` (colour JPEG/PNG/raw, depth 16-bit PNG/raw with its scale)."""
    if encoding not in COLOR_ENCODINGS:
        raise ValueError(f"encoding must be one of {COLOR_ENCODINGS}, got {encoding!r}")
    if depth_encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"depth_encoding must be one of {DEPTH_ENCODINGS}, got {depth_encoding!r}")
    return pb.FrameRequest(
        session_id=session_id,
        index=int(frame.index),
        timestamp=float(frame.timestamp),
        color=encode_color(frame.color, encoding, jpeg_quality),
        depth=encode_depth(frame.depth, depth_encoding, depth_scale),
        pose=pose_to_pb(frame.pose),
        intrinsics=intrinsics_to_pb(frame.intrinsics),
        want_label_image=want_label_image,
    )


def _points(msg: pb.FrameResult) -> tuple[np.ndarray, ...]:
    n = int(msg.num_points)
    if not msg.HasField("point_ids"):
        empty = np.zeros(0, np.float32)
        return np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), empty
    ids = array_from_pb(msg.point_ids, "point_ids", np.int64).reshape(n)
    xyz = array_from_pb(msg.xyz, "xyz", np.float32).reshape(n, 3)
    labels = array_from_pb(msg.labels, "labels", np.uint8).reshape(n)
    conf = array_from_pb(msg.confidence, "confidence", np.float32).reshape(n)
    return ids, xyz, labels, conf


def frame_result(msg: pb.FrameResult, latency_ms: float | None = None,
                 send_lag_ms: float | None = None) -> FrameResult:
    """``FrameResult`` message -> :class:`FrameResult` with numpy arrays."""
    ids, xyz, labels, conf = _points(msg)
    error = None
    if msg.status == pb.FRAME_STATUS_REJECTED:
        error = error_for(msg.error.code, msg.error.message)
    label_image = decode_label_image(msg.label_image) if msg.label_image.png else None
    return FrameResult(
        frame_index=int(msg.index),
        timestamp=msg.timestamp,
        status=STATUS_NAMES.get(msg.status, "unknown"),
        point_ids=ids,
        xyz=xyz,
        labels=labels,
        confidence=conf,
        label_image=label_image,
        timings_ms=dict(msg.timings_ms),
        map_points=int(msg.map_points),
        frames_dropped=int(msg.frames_dropped),
        error=error,
        latency_ms=latency_ms,
        send_lag_ms=send_lag_ms,
        snapshot_index=_optional_index(msg),
    )


def map_data(chunks: list[pb.MapChunk]) -> MapData:
    """The chunks of one GetMap call -> :class:`MapData` (checked complete and in order)."""
    total = chunks[0].total_points if chunks else 0
    offset = 0
    for chunk in chunks:
        if chunk.offset != offset:
            raise FapcError(f"map chunk at offset {chunk.offset}, expected {offset}")
        offset += chunk.num_points
    if offset != total:
        raise FapcError(f"map has {total} points but the chunks hold {offset}")

    def cat(name: str, dtype: type, width: int) -> np.ndarray:
        parts = [array_from_pb(getattr(c, name), name, dtype) for c in chunks if c.num_points]
        shape = (0, width) if width > 1 else (0,)
        out = np.concatenate(parts) if parts else np.zeros(shape, dtype)
        return out.reshape(-1, width) if width > 1 else out.reshape(-1)

    return MapData(
        xyz=cat("xyz", np.float32, 3),
        color=cat("color", np.uint8, 3),
        labels=cat("labels", np.uint8, 1),
        confidence=cat("confidence", np.float32, 1),
        observations=cat("observations", np.int32, 1),
        frames_observed=cat("frames_observed", np.int32, 1)
        if all(c.HasField("frames_observed") for c in chunks if c.num_points) else None,
    )


def _copied(cls: type[T], msg: Any, **given: Any) -> T:
    """A ``cls`` record whose fields not in ``given`` are ``msg``'s fields of the same name."""
    copied = {f.name: getattr(msg, f.name) for f in fields(cls) if f.name not in given}
    return cls(**copied, **given)


def _optional_index(msg: Any) -> int | None:
    return int(msg.snapshot_index) if msg.HasField("snapshot_index") else None


def limits(msg: pb.ServerLimits) -> Limits:
    return _copied(Limits, msg)


def session(msg: pb.Session) -> Session:
    return Session(id=msg.session_id, config=msg.config, limits=limits(msg.limits),
                   last_frame_index=int(msg.last_frame_index), resumed=msg.resumed)


def session_info(msg: pb.SessionInfo) -> SessionInfo:
    world = world_from_pb(msg.world) if msg.HasField("world") else None
    return _copied(SessionInfo, msg, id=msg.session_id, snapshot_index=_optional_index(msg),
                   world=world)


def server_info(msg: pb.ServerInfo) -> ServerInfo:
    return _copied(
        ServerInfo, msg, limits=limits(msg.limits),
        load={f.name: getattr(msg.load, f.name) for f in msg.load.DESCRIPTOR.fields},
        class_names=tuple(c.name for c in msg.classes),
        palette=np.array([(c.red, c.green, c.blue) for c in msg.classes],
                         np.uint8).reshape(-1, 3),
    )
