from fapc.v1 import types_pb2 as _types_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class BacklogPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    BACKLOG_POLICY_UNSPECIFIED: _ClassVar[BacklogPolicy]
    BACKLOG_POLICY_ALL: _ClassVar[BacklogPolicy]
    BACKLOG_POLICY_LATEST: _ClassVar[BacklogPolicy]

class FrameErrorPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_ERROR_POLICY_UNSPECIFIED: _ClassVar[FrameErrorPolicy]
    FRAME_ERROR_POLICY_END_STREAM: _ClassVar[FrameErrorPolicy]
    FRAME_ERROR_POLICY_REPORT: _ClassVar[FrameErrorPolicy]

class FrameStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_STATUS_UNSPECIFIED: _ClassVar[FrameStatus]
    FRAME_STATUS_PROCESSED: _ClassVar[FrameStatus]
    FRAME_STATUS_DROPPED: _ClassVar[FrameStatus]
    FRAME_STATUS_SKIPPED: _ClassVar[FrameStatus]
    FRAME_STATUS_REJECTED: _ClassVar[FrameStatus]
BACKLOG_POLICY_UNSPECIFIED: BacklogPolicy
BACKLOG_POLICY_ALL: BacklogPolicy
BACKLOG_POLICY_LATEST: BacklogPolicy
FRAME_ERROR_POLICY_UNSPECIFIED: FrameErrorPolicy
FRAME_ERROR_POLICY_END_STREAM: FrameErrorPolicy
FRAME_ERROR_POLICY_REPORT: FrameErrorPolicy
FRAME_STATUS_UNSPECIFIED: FrameStatus
FRAME_STATUS_PROCESSED: FrameStatus
FRAME_STATUS_DROPPED: FrameStatus
FRAME_STATUS_SKIPPED: FrameStatus
FRAME_STATUS_REJECTED: FrameStatus

class ResultOptions(_message.Message):
    __slots__ = ("points", "label_image")
    POINTS_FIELD_NUMBER: _ClassVar[int]
    LABEL_IMAGE_FIELD_NUMBER: _ClassVar[int]
    points: bool
    label_image: bool
    def __init__(self, points: _Optional[bool] = ..., label_image: _Optional[bool] = ...) -> None: ...

class SessionConfig(_message.Message):
    __slots__ = ("intrinsics", "depth_scale", "model", "points_per_frame", "backlog", "results", "frame_errors", "max_points", "min_depth", "max_depth", "name", "camera_axes", "world_up", "floor_height")
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    POINTS_PER_FRAME_FIELD_NUMBER: _ClassVar[int]
    BACKLOG_FIELD_NUMBER: _ClassVar[int]
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ERRORS_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_FIELD_NUMBER: _ClassVar[int]
    MIN_DEPTH_FIELD_NUMBER: _ClassVar[int]
    MAX_DEPTH_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    CAMERA_AXES_FIELD_NUMBER: _ClassVar[int]
    WORLD_UP_FIELD_NUMBER: _ClassVar[int]
    FLOOR_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    intrinsics: _types_pb2.CameraIntrinsics
    depth_scale: float
    model: str
    points_per_frame: int
    backlog: BacklogPolicy
    results: ResultOptions
    frame_errors: FrameErrorPolicy
    max_points: int
    min_depth: float
    max_depth: float
    name: str
    camera_axes: _types_pb2.CameraAxes
    world_up: _types_pb2.Vector3
    floor_height: float
    def __init__(self, intrinsics: _Optional[_Union[_types_pb2.CameraIntrinsics, _Mapping]] = ..., depth_scale: _Optional[float] = ..., model: _Optional[str] = ..., points_per_frame: _Optional[int] = ..., backlog: _Optional[_Union[BacklogPolicy, str]] = ..., results: _Optional[_Union[ResultOptions, _Mapping]] = ..., frame_errors: _Optional[_Union[FrameErrorPolicy, str]] = ..., max_points: _Optional[int] = ..., min_depth: _Optional[float] = ..., max_depth: _Optional[float] = ..., name: _Optional[str] = ..., camera_axes: _Optional[_Union[_types_pb2.CameraAxes, str]] = ..., world_up: _Optional[_Union[_types_pb2.Vector3, _Mapping]] = ..., floor_height: _Optional[float] = ...) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_sessions", "max_message_bytes", "idle_timeout_s", "max_points_per_session", "max_points_per_frame", "max_queued_frames", "max_points_total", "max_frame_pixels", "max_observers_per_session", "max_observers")
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    IDLE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_PER_SESSION_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_PER_FRAME_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUED_FRAMES_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAME_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_OBSERVERS_PER_SESSION_FIELD_NUMBER: _ClassVar[int]
    MAX_OBSERVERS_FIELD_NUMBER: _ClassVar[int]
    max_sessions: int
    max_message_bytes: int
    idle_timeout_s: float
    max_points_per_session: int
    max_points_per_frame: int
    max_queued_frames: int
    max_points_total: int
    max_frame_pixels: int
    max_observers_per_session: int
    max_observers: int
    def __init__(self, max_sessions: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., idle_timeout_s: _Optional[float] = ..., max_points_per_session: _Optional[int] = ..., max_points_per_frame: _Optional[int] = ..., max_queued_frames: _Optional[int] = ..., max_points_total: _Optional[int] = ..., max_frame_pixels: _Optional[int] = ..., max_observers_per_session: _Optional[int] = ..., max_observers: _Optional[int] = ...) -> None: ...

class Session(_message.Message):
    __slots__ = ("session_id", "config", "limits", "last_frame_index", "resumed")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    LAST_FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    RESUMED_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    config: SessionConfig
    limits: ServerLimits
    last_frame_index: int
    resumed: bool
    def __init__(self, session_id: _Optional[str] = ..., config: _Optional[_Union[SessionConfig, _Mapping]] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., last_frame_index: _Optional[int] = ..., resumed: _Optional[bool] = ...) -> None: ...

class SessionRef(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class FrameRequest(_message.Message):
    __slots__ = ("session_id", "index", "timestamp", "color", "depth", "pose", "intrinsics", "want_label_image")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    WANT_LABEL_IMAGE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    index: int
    timestamp: float
    color: _types_pb2.ColorImage
    depth: _types_pb2.DepthImage
    pose: _types_pb2.Pose
    intrinsics: _types_pb2.CameraIntrinsics
    want_label_image: bool
    def __init__(self, session_id: _Optional[str] = ..., index: _Optional[int] = ..., timestamp: _Optional[float] = ..., color: _Optional[_Union[_types_pb2.ColorImage, _Mapping]] = ..., depth: _Optional[_Union[_types_pb2.DepthImage, _Mapping]] = ..., pose: _Optional[_Union[_types_pb2.Pose, _Mapping]] = ..., intrinsics: _Optional[_Union[_types_pb2.CameraIntrinsics, _Mapping]] = ..., want_label_image: _Optional[bool] = ...) -> None: ...

class ErrorStatus(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class LabelImage(_message.Message):
    __slots__ = ("png", "width", "height")
    PNG_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    png: bytes
    width: int
    height: int
    def __init__(self, png: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class FrameResult(_message.Message):
    __slots__ = ("index", "timestamp", "status", "num_points", "point_ids", "xyz", "labels", "confidence", "label_image", "timings_ms", "map_points", "frames_dropped", "error", "snapshot_index")
    class TimingsMsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    POINT_IDS_FIELD_NUMBER: _ClassVar[int]
    XYZ_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    LABEL_IMAGE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_MS_FIELD_NUMBER: _ClassVar[int]
    MAP_POINTS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    SNAPSHOT_INDEX_FIELD_NUMBER: _ClassVar[int]
    index: int
    timestamp: float
    status: FrameStatus
    num_points: int
    point_ids: _types_pb2.Array
    xyz: _types_pb2.Array
    labels: _types_pb2.Array
    confidence: _types_pb2.Array
    label_image: LabelImage
    timings_ms: _containers.ScalarMap[str, float]
    map_points: int
    frames_dropped: int
    error: ErrorStatus
    snapshot_index: int
    def __init__(self, index: _Optional[int] = ..., timestamp: _Optional[float] = ..., status: _Optional[_Union[FrameStatus, str]] = ..., num_points: _Optional[int] = ..., point_ids: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., xyz: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., labels: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., confidence: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., label_image: _Optional[_Union[LabelImage, _Mapping]] = ..., timings_ms: _Optional[_Mapping[str, float]] = ..., map_points: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., error: _Optional[_Union[ErrorStatus, _Mapping]] = ..., snapshot_index: _Optional[int] = ...) -> None: ...

class GetMapRequest(_message.Message):
    __slots__ = ("session_id", "max_points_per_chunk")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_PER_CHUNK_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    max_points_per_chunk: int
    def __init__(self, session_id: _Optional[str] = ..., max_points_per_chunk: _Optional[int] = ...) -> None: ...

class MapChunk(_message.Message):
    __slots__ = ("offset", "num_points", "total_points", "xyz", "color", "labels", "confidence", "observations", "frames_observed", "point_ids")
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_POINTS_FIELD_NUMBER: _ClassVar[int]
    XYZ_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_OBSERVED_FIELD_NUMBER: _ClassVar[int]
    POINT_IDS_FIELD_NUMBER: _ClassVar[int]
    offset: int
    num_points: int
    total_points: int
    xyz: _types_pb2.Array
    color: _types_pb2.Array
    labels: _types_pb2.Array
    confidence: _types_pb2.Array
    observations: _types_pb2.Array
    frames_observed: _types_pb2.Array
    point_ids: _types_pb2.Array
    def __init__(self, offset: _Optional[int] = ..., num_points: _Optional[int] = ..., total_points: _Optional[int] = ..., xyz: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., color: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., labels: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., confidence: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., observations: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., frames_observed: _Optional[_Union[_types_pb2.Array, _Mapping]] = ..., point_ids: _Optional[_Union[_types_pb2.Array, _Mapping]] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "name", "config", "created_unix", "last_active_unix", "frames_processed", "frames_dropped", "frames_rejected", "frames_skipped", "map_points", "last_frame_index", "streaming", "memory_bytes", "snapshot_index", "world", "observers")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    CREATED_UNIX_FIELD_NUMBER: _ClassVar[int]
    LAST_ACTIVE_UNIX_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_REJECTED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SKIPPED_FIELD_NUMBER: _ClassVar[int]
    MAP_POINTS_FIELD_NUMBER: _ClassVar[int]
    LAST_FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    STREAMING_FIELD_NUMBER: _ClassVar[int]
    MEMORY_BYTES_FIELD_NUMBER: _ClassVar[int]
    SNAPSHOT_INDEX_FIELD_NUMBER: _ClassVar[int]
    WORLD_FIELD_NUMBER: _ClassVar[int]
    OBSERVERS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    name: str
    config: SessionConfig
    created_unix: float
    last_active_unix: float
    frames_processed: int
    frames_dropped: int
    frames_rejected: int
    frames_skipped: int
    map_points: int
    last_frame_index: int
    streaming: bool
    memory_bytes: int
    snapshot_index: int
    world: _types_pb2.WorldFrame
    observers: int
    def __init__(self, session_id: _Optional[str] = ..., name: _Optional[str] = ..., config: _Optional[_Union[SessionConfig, _Mapping]] = ..., created_unix: _Optional[float] = ..., last_active_unix: _Optional[float] = ..., frames_processed: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., frames_rejected: _Optional[int] = ..., frames_skipped: _Optional[int] = ..., map_points: _Optional[int] = ..., last_frame_index: _Optional[int] = ..., streaming: _Optional[bool] = ..., memory_bytes: _Optional[int] = ..., snapshot_index: _Optional[int] = ..., world: _Optional[_Union[_types_pb2.WorldFrame, _Mapping]] = ..., observers: _Optional[int] = ...) -> None: ...

class ListSessionsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListSessionsResponse(_message.Message):
    __slots__ = ("sessions",)
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    sessions: _containers.RepeatedCompositeFieldContainer[SessionInfo]
    def __init__(self, sessions: _Optional[_Iterable[_Union[SessionInfo, _Mapping]]] = ...) -> None: ...

class GetServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerLoad(_message.Message):
    __slots__ = ("sessions", "streaming_sessions", "queued_frames", "busy_workers", "frames_processed", "map_points", "observers")
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    STREAMING_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    QUEUED_FRAMES_FIELD_NUMBER: _ClassVar[int]
    BUSY_WORKERS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    MAP_POINTS_FIELD_NUMBER: _ClassVar[int]
    OBSERVERS_FIELD_NUMBER: _ClassVar[int]
    sessions: int
    streaming_sessions: int
    queued_frames: int
    busy_workers: int
    frames_processed: int
    map_points: int
    observers: int
    def __init__(self, sessions: _Optional[int] = ..., streaming_sessions: _Optional[int] = ..., queued_frames: _Optional[int] = ..., busy_workers: _Optional[int] = ..., frames_processed: _Optional[int] = ..., map_points: _Optional[int] = ..., observers: _Optional[int] = ...) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("version", "model", "device", "limits", "load", "workers", "torch_threads", "uptime_s", "serving", "classes", "no_label")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    LOAD_FIELD_NUMBER: _ClassVar[int]
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    TORCH_THREADS_FIELD_NUMBER: _ClassVar[int]
    UPTIME_S_FIELD_NUMBER: _ClassVar[int]
    SERVING_FIELD_NUMBER: _ClassVar[int]
    CLASSES_FIELD_NUMBER: _ClassVar[int]
    NO_LABEL_FIELD_NUMBER: _ClassVar[int]
    version: str
    model: str
    device: str
    limits: ServerLimits
    load: ServerLoad
    workers: int
    torch_threads: int
    uptime_s: float
    serving: bool
    classes: _containers.RepeatedCompositeFieldContainer[LabelClass]
    no_label: int
    def __init__(self, version: _Optional[str] = ..., model: _Optional[str] = ..., device: _Optional[str] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., load: _Optional[_Union[ServerLoad, _Mapping]] = ..., workers: _Optional[int] = ..., torch_threads: _Optional[int] = ..., uptime_s: _Optional[float] = ..., serving: _Optional[bool] = ..., classes: _Optional[_Iterable[_Union[LabelClass, _Mapping]]] = ..., no_label: _Optional[int] = ...) -> None: ...

class LabelClass(_message.Message):
    __slots__ = ("name", "nyu40_id", "red", "green", "blue")
    NAME_FIELD_NUMBER: _ClassVar[int]
    NYU40_ID_FIELD_NUMBER: _ClassVar[int]
    RED_FIELD_NUMBER: _ClassVar[int]
    GREEN_FIELD_NUMBER: _ClassVar[int]
    BLUE_FIELD_NUMBER: _ClassVar[int]
    name: str
    nyu40_id: int
    red: int
    green: int
    blue: int
    def __init__(self, name: _Optional[str] = ..., nyu40_id: _Optional[int] = ..., red: _Optional[int] = ..., green: _Optional[int] = ..., blue: _Optional[int] = ...) -> None: ...

class WatchRequest(_message.Message):
    __slots__ = ("session_id", "map", "max_points_per_chunk", "color")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_PER_CHUNK_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    map: bool
    max_points_per_chunk: int
    color: bool
    def __init__(self, session_id: _Optional[str] = ..., map: _Optional[bool] = ..., max_points_per_chunk: _Optional[int] = ..., color: _Optional[bool] = ...) -> None: ...

class SessionUpdate(_message.Message):
    __slots__ = ("map", "frame")
    MAP_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    map: MapChunk
    frame: FrameUpdate
    def __init__(self, map: _Optional[_Union[MapChunk, _Mapping]] = ..., frame: _Optional[_Union[FrameUpdate, _Mapping]] = ...) -> None: ...

class FrameUpdate(_message.Message):
    __slots__ = ("result", "pose", "color", "missed")
    RESULT_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    MISSED_FIELD_NUMBER: _ClassVar[int]
    result: FrameResult
    pose: _types_pb2.Pose
    color: _types_pb2.ColorImage
    missed: int
    def __init__(self, result: _Optional[_Union[FrameResult, _Mapping]] = ..., pose: _Optional[_Union[_types_pb2.Pose, _Mapping]] = ..., color: _Optional[_Union[_types_pb2.ColorImage, _Mapping]] = ..., missed: _Optional[int] = ...) -> None: ...
