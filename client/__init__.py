"""Client library, dataset replay and load tester of the FAPC service.

Public API::

    from fapc.client import Client, AsyncClient

    with Client("localhost:50051") as client:
        replay = client.replay("path/to/scan", fps=None, encoding="jpeg")  # or any frames
        for result in replay:              # FrameResult: labels, xyz, confidence (numpy)
            ...
        client.get_map(replay.session_id).write_ply("map.ply")
        client.close_session(replay.session_id)

Errors are :class:`FapcError` subclasses (never ``grpc.RpcError``). Poses of AR,
Unity and ROS sources: :mod:`fapc.client.poses` (docs/frames.md).
"""

from fapc.client import poses
from fapc.client._aio import AsyncClient, AsyncResilientStream
from fapc.client._channel import channel_options
from fapc.client._client import Client, Replay, ResilientStream
from fapc.client._codec import (
    FrameResult,
    Limits,
    MapData,
    ServerInfo,
    Session,
    SessionInfo,
    frame_request,
    session_config,
)
from fapc.client._errors import (
    Cancelled,
    DeadlineExceeded,
    FapcError,
    InvalidFrame,
    MessageTooLarge,
    PreconditionFailed,
    ServerBusy,
    ServerUnavailable,
    SessionNotFound,
    SnapshotCorrupt,
)
from fapc.client._stream import ReconnectPolicy, Recovery
from fapc.client._watch import FrameUpdate
from fapc.client.ply import read_ply, write_ply
from fapc.wire import SESSION_HEADER

__all__ = [
    "SESSION_HEADER",
    "AsyncClient",
    "AsyncResilientStream",
    "Cancelled",
    "Client",
    "DeadlineExceeded",
    "FapcError",
    "FrameResult",
    "FrameUpdate",
    "InvalidFrame",
    "Limits",
    "MapData",
    "MessageTooLarge",
    "PreconditionFailed",
    "ReconnectPolicy",
    "Recovery",
    "Replay",
    "ResilientStream",
    "ServerBusy",
    "ServerInfo",
    "ServerUnavailable",
    "Session",
    "SessionInfo",
    "SessionNotFound",
    "SnapshotCorrupt",
    "channel_options",
    "frame_request",
    "poses",
    "read_ply",
    "session_config",
    "write_ply",
]
