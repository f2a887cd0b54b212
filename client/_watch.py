"""Watching a session (``WatchSession``) without the I/O: the request, and how its
messages are read. :meth:`Client.watch` and :meth:`AsyncClient.watch` only make the call (as
:mod:`fapc.client._calls` is for the unary calls: a watch is a stream without a deadline).

An observer receives first the map so far (one :class:`~fapc.client.MapData`, assembled
from its chunks), then one :class:`FrameUpdate` per frame the session answers, in order;
a slow observer is sent only the newest, whose ``missed`` says how many it was not sent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fapc.client import _codec as codec
from fapc.client._calls import SessionLike, map_chunk_points, session_id
from fapc.client._errors import FapcError
from fapc.v1 import service_pb2 as pb
from fapc.wire import WireError, decode_color, pose_from_pb


@dataclass(frozen=True)
class FrameUpdate:
    """What one frame of a watched session did, as its streaming client was answered."""

    result: codec.FrameResult  # the frame's result, with the points it touched
    pose: np.ndarray | None  # (4, 4) float64 camera-to-world as the client sent it (the
    #   session's camera_axes, the client's world frame, metres); None unless PROCESSED
    color: np.ndarray | None  # (H, W, 3) uint8 RGB, when the watch asked for colour
    missed: int  # updates of this session not sent to this observer since its last one


def watch_request(session: SessionLike, max_message_bytes: int, *, map: bool, color: bool,
                  max_points_per_chunk: int = 0) -> pb.WatchRequest:
    """The request; map chunks are asked no larger than ``max_message_bytes`` (the
    client's receive limit), as GetMap's."""
    if not isinstance(map, bool) or not isinstance(color, bool):
        raise TypeError(f"map and color must be bools, got {map!r} and {color!r}")
    return pb.WatchRequest(session_id=session_id(session), map=map, color=color,
                           max_points_per_chunk=map_chunk_points(max_message_bytes,
                                                                 max_points_per_chunk))


class WatchReader:
    """``SessionUpdate`` messages -> :class:`MapData` (once its last chunk came) and
    :class:`FrameUpdate`\\ s."""

    def __init__(self) -> None:
        self._chunks: list[pb.MapChunk] = []

    def read(self, msg: pb.SessionUpdate) -> codec.MapData | FrameUpdate | None:
        """The update ``msg`` completes, or None (a map chunk before the last)."""
        if msg.HasField("map"):
            self._chunks.append(msg.map)
            if msg.map.offset + msg.map.num_points < msg.map.total_points:
                return None
            chunks, self._chunks = self._chunks, []
            return codec.map_data(chunks)
        frame = msg.frame
        try:
            pose = pose_from_pb(frame.pose, "pose") if frame.HasField("pose") else None
            color = decode_color(frame.color, "color") if frame.HasField("color") else None
        except WireError as e:
            raise FapcError(f"watch: frame {frame.result.index}: {e}") from None
        return FrameUpdate(codec.frame_result(frame.result), pose, color, int(frame.missed))
