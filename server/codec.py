"""Server side of the wire: ``FrameRequest`` -> :class:`Frame` -> the pipeline's step ->
``FrameResult``; the map as ``MapChunk``s; the bounds on a result's size."""

from __future__ import annotations

import time
from collections.abc import Iterator

import grpc
import numpy as np

from fapc.data.frame import Frame, Intrinsics
from fapc.data.labels import CLASS_NAMES, PALETTE, SCANNET20_NYU40_IDS
from fapc.pipeline import FrameError, FrameOutput, MapPoints, OnlineSegmenter
from fapc.server.errors import ServiceError
from fapc.v1 import service_pb2 as pb
from fapc.wire import (
    WireError,
    array_to_pb,
    decode_color,
    decode_depth,
    encode_label_image,
    intrinsics_from_pb,
    pose_from_pb,
)

# xyz f32, colour u8, label u8, confidence f32, observations and frames i32, id i64
MAP_BYTES_PER_POINT = 12 + 3 + 1 + 4 + 4 + 4 + 8
MESSAGE_OVERHEAD = 4096  # bytes kept free in each map chunk for framing and small fields
MIN_CHUNK_POINTS = 1024  # GetMap chunks at least (a smaller ask is read as this): few chunks
MAX_CHUNK_BYTES = 4 << 20  # GetMap chunks at most: each takes the event loop a few ms only
RESULT_BYTES_PER_POINT = 8 + 12 + 1 + 4  # id i64, xyz f32, label u8, confidence f32
_MAP_DTYPES = {"xyz": np.float32, "color": np.uint8, "labels": np.uint8,  # MapChunk arrays
               "confidence": np.float32, "observations": np.int32, "frames_observed": np.int32}


def result_bytes_bound(points_per_frame: int, points: bool, width: int, height: int,
                       label_image: bool) -> int:
    """At least the size of any PROCESSED ``FrameResult`` of a session: a frame touches at
    most ``points_per_frame`` points, and an 8-bit PNG is at most its filtered rows
    ((width + 1) x height bytes) plus deflate's stored-block and PNG's chunk framing
    (under 0.2 %)."""
    size = MESSAGE_OVERHEAD
    if points:
        size += points_per_frame * RESULT_BYTES_PER_POINT
    if label_image:
        raw = (width + 1) * height
        size += raw + raw // 512 + 1024
    return size


def result_bytes(cfg: pb.SessionConfig, k: Intrinsics, label_image: bool) -> int:
    """The most bytes one frame's result of a session ``cfg`` (camera ``k``) can take."""
    return result_bytes_bound(int(cfg.points_per_frame), cfg.results.points, k.width,
                              k.height, label_image)


def check_result_size(cfg: pb.SessionConfig, k: Intrinsics, max_message_bytes: int,
                      label_image: bool) -> None:
    """``INVALID_ARGUMENT`` when a frame's result could exceed the message limit: the frame
    would be fused and its answer never delivered."""
    need = result_bytes(cfg, k, label_image)
    if need > max_message_bytes:
        what = "points_per_frame and the label image" if label_image else "points_per_frame"
        raise ServiceError(
            grpc.StatusCode.INVALID_ARGUMENT,
            f"{what}: a result could take {need} bytes, over the server's max_message_bytes "
            f"{max_message_bytes}; ask for fewer points per frame"
            + (", no label image" if label_image else "") + " or results without points")


def decode_frame(request: pb.FrameRequest, session_k: Intrinsics, depth_scale: float) -> Frame:
    """Decode a frame of a session (``pose`` None: the client marked it invalid);
    :class:`WireError` naming the field when malformed. Resolutions are checked before
    images are decoded; the pose only for shape (finite and rigid: the pipeline's check)."""
    expect = (session_k.width, session_k.height)
    if not request.HasField("depth") or not request.depth.data:
        raise WireError("depth", "is missing (empty frame?)")
    if not request.HasField("color") or not request.color.data:
        raise WireError("color", "is missing")
    if not request.HasField("pose"):
        raise WireError("pose", "is missing (set pose.invalid when the source has no pose)")
    depth = decode_depth(request.depth, depth_scale, "depth", expect)
    color = decode_color(request.color, "color", expect)
    k = session_k
    if request.HasField("intrinsics"):
        k = intrinsics_from_pb(request.intrinsics, "intrinsics")
        if (k.width, k.height) != expect:
            raise WireError("intrinsics", f"are for {k.width}x{k.height}, the session is "
                            f"{expect[0]}x{expect[1]}")
    return Frame(color=color, depth=depth, intrinsics=k, pose=pose_from_pb(request.pose, "pose"),
                 timestamp=float(request.timestamp), index=int(request.index))


def frame_result(request: pb.FrameRequest, out: FrameOutput, *, points: bool,
                 frames_dropped: int) -> pb.FrameResult:
    """The answer to a fused frame; arrays only when the session asked for points."""
    msg = pb.FrameResult(index=request.index, timestamp=request.timestamp,
                         status=pb.FRAME_STATUS_PROCESSED, num_points=len(out.point_ids),
                         map_points=out.map_points, frames_dropped=frames_dropped)
    if points:
        msg.point_ids.CopyFrom(array_to_pb(out.point_ids.astype(np.int64, copy=False)))
        msg.xyz.CopyFrom(array_to_pb(out.xyz.astype(np.float32, copy=False)))
        msg.labels.CopyFrom(array_to_pb(out.labels.astype(np.uint8, copy=False)))
        msg.confidence.CopyFrom(array_to_pb(out.confidence.astype(np.float32, copy=False)))
    if out.label_image is not None:
        msg.label_image.CopyFrom(encode_label_image(out.label_image))
    return msg


def step_frame(seg: OnlineSegmenter, request: pb.FrameRequest, cfg: pb.SessionConfig,
               k: Intrinsics, max_message_bytes: int, frames_dropped: int,
               points: bool) -> pb.FrameResult | None:
    """Worker thread: decode ``request`` (a frame of the session ``cfg``, camera ``k``),
    fuse it into ``seg`` and encode its result (with the touched points when ``points``);
    None when its pose is marked invalid. A bad frame raises ServiceError naming the
    field, the map unchanged."""
    t0 = time.perf_counter()
    try:
        frame = decode_frame(request, k, cfg.depth_scale)
    except WireError as e:
        raise ServiceError(grpc.StatusCode.INVALID_ARGUMENT,
                           f"frame {request.index}: {e}") from None
    decode_ms = (time.perf_counter() - t0) * 1000.0
    if frame.pose is None:  # marked invalid: SKIPPED
        return None
    if request.want_label_image and not cfg.results.label_image:  # this frame's own ask
        try:
            check_result_size(cfg, k, max_message_bytes, True)
        except ServiceError as e:
            raise ServiceError(e.code, f"frame {request.index}: want_label_image: "
                               f"{e.message}") from None
    try:
        out = seg.step(frame, label_image=request.want_label_image or cfg.results.label_image)
    except FrameError as e:
        raise ServiceError(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
    t1 = time.perf_counter()
    msg = frame_result(request, out, points=points, frames_dropped=frames_dropped)
    msg.timings_ms.update(out.timings_ms)
    msg.timings_ms["wire_decode"] = decode_ms
    msg.timings_ms["result_encode"] = (time.perf_counter() - t1) * 1000.0
    return msg


def status_result(request_index: int, timestamp: float, status: int, *, map_points: int,
                  frames_dropped: int, code: int = 0, message: str = "") -> pb.FrameResult:
    """A result without points: DROPPED, SKIPPED or REJECTED (with its error status)."""
    msg = pb.FrameResult(index=request_index, timestamp=timestamp, status=status,
                         map_points=map_points, frames_dropped=frames_dropped)
    if status == pb.FRAME_STATUS_REJECTED:
        msg.error.CopyFrom(pb.ErrorStatus(code=code, message=message))
    return msg


def label_classes() -> list[pb.LabelClass]:
    """``ServerInfo.classes``: entry i names class index i, with its NYU40 id and colour."""
    return [pb.LabelClass(name=name, nyu40_id=nyu40, red=int(r), green=int(g), blue=int(b))
            for name, nyu40, (r, g, b) in zip(CLASS_NAMES, SCANNET20_NYU40_IDS, PALETTE,
                                              strict=True)]


def map_chunk_points(max_message_bytes: int, requested: int) -> int:
    """Points per GetMap chunk: ``requested`` (0: as many as fit) but at least
    :data:`MIN_CHUNK_POINTS`, so a map is never thousands of tiny messages that starve
    other calls; each chunk under the message limit and :data:`MAX_CHUNK_BYTES`."""
    room = min(max_message_bytes, MAX_CHUNK_BYTES) - MESSAGE_OVERHEAD
    fit = max(1, room // MAP_BYTES_PER_POINT)
    return min(fit, max(requested, MIN_CHUNK_POINTS)) if requested > 0 else fit


def map_chunks(points: MapPoints, per_chunk: int) -> Iterator[pb.MapChunk]:
    """The map as chunks of at most ``per_chunk`` points (one empty chunk for an empty map),
    built one at a time so a big map is not held twice as messages."""
    total = len(points.xyz)
    for start in range(0, max(total, 1), per_chunk):
        end = min(total, start + per_chunk)
        arrays = {name: array_to_pb(getattr(points, name)[start:end].astype(dtype, copy=False))
                  for name, dtype in _MAP_DTYPES.items()}
        yield pb.MapChunk(offset=start, num_points=end - start, total_points=total,
                          point_ids=array_to_pb(np.arange(start, end, dtype=np.int64)),  # = row
                          **arrays)
