"""A session's settings: the client's request checked against the server's limits and
filled with its defaults, the limits a resumed session must fit, and the segmenter
settings they make."""

from __future__ import annotations

import math
from dataclasses import replace

import grpc

from fapc.data.frame import Intrinsics
from fapc.geometry.frames import unit_up
from fapc.pipeline import SegmenterConfig
from fapc.server import codec
from fapc.server.config import ServerConfig
from fapc.server.errors import ServiceError
from fapc.v1 import service_pb2 as pb
from fapc.v1 import types_pb2 as tpb
from fapc.wire import DEFAULT_DEPTH_SCALE, WireError, intrinsics_from_pb

MAX_NAME_BYTES = 200
CAMERA_AXES = {tpb.CAMERA_AXES_OPENCV: "opencv", tpb.CAMERA_AXES_OPENGL: "opengl"}


def effective_config(request: pb.SessionConfig, config: ServerConfig, model_name: str
                     ) -> tuple[pb.SessionConfig, Intrinsics]:
    """The request with defaults filled in; ``ServiceError(INVALID_ARGUMENT)`` when bad."""
    bad = grpc.StatusCode.INVALID_ARGUMENT
    if not request.HasField("intrinsics"):
        raise ServiceError(bad, "intrinsics: required (camera and resolution of the frames)")
    try:
        k = intrinsics_from_pb(request.intrinsics, "intrinsics")
    except WireError as e:
        raise ServiceError(bad, str(e)) from None
    lim, seg = config.limits, config.segmenter
    if k.width * k.height > lim.max_frame_pixels:
        raise ServiceError(bad, f"intrinsics: {k.width}x{k.height} is {k.width * k.height} "
                           f"pixels, over the server's max_frame_pixels {lim.max_frame_pixels}")
    out = pb.SessionConfig()
    out.CopyFrom(request)
    if request.model and request.model != model_name:
        raise ServiceError(bad, f"model: this server runs {model_name!r}, not {request.model!r}")
    out.model = model_name
    if request.depth_scale and not 0 < request.depth_scale < math.inf:  # 0: the default
        raise ServiceError(bad, f"depth_scale: must be a finite number > 0 (depth units per "
                           f"metre), got {request.depth_scale}")
    out.depth_scale = request.depth_scale or DEFAULT_DEPTH_SCALE
    if request.points_per_frame > lim.max_points_per_frame:
        raise ServiceError(bad, f"points_per_frame: {request.points_per_frame} is over the "
                           f"server's limit {lim.max_points_per_frame}")
    out.points_per_frame = request.points_per_frame or seg.points_per_frame
    out.max_points = min(request.max_points or lim.max_points_per_session,
                         lim.max_points_per_session)
    out.min_depth = request.min_depth or seg.min_depth
    out.max_depth = request.max_depth or seg.max_depth
    if not 0 <= out.min_depth < out.max_depth:
        raise ServiceError(bad, f"min_depth/max_depth: need 0 <= min < max, got "
                           f"{out.min_depth}, {out.max_depth}")
    if len(request.name.encode()) > MAX_NAME_BYTES:
        raise ServiceError(bad, f"name: at most {MAX_NAME_BYTES} bytes")
    for name, enum in (("backlog", pb.BacklogPolicy), ("frame_errors", pb.FrameErrorPolicy)):
        value = getattr(request, name)
        if value not in enum.values():
            raise ServiceError(bad, f"{name}: {value} is not a {enum.DESCRIPTOR.name} "
                               f"({', '.join(f'{v} {k}' for k, v in enum.items())})")
    out.backlog = request.backlog or pb.BACKLOG_POLICY_ALL
    out.frame_errors = request.frame_errors or pb.FRAME_ERROR_POLICY_END_STREAM
    out.results.points = request.results.points if request.results.HasField("points") else True
    out.results.label_image = request.results.label_image
    codec.check_result_size(out, k, lim.max_message_bytes, out.results.label_image)
    _world_conventions(request, out)
    return out, k


def _world_conventions(request: pb.SessionConfig, out: pb.SessionConfig) -> None:
    """Check and fill camera_axes, world_up (normalised) and floor_height."""
    bad = grpc.StatusCode.INVALID_ARGUMENT
    if request.camera_axes not in tpb.CameraAxes.values():
        raise ServiceError(bad, f"camera_axes: {request.camera_axes} is not a CameraAxes "
                           f"({', '.join(f'{v} {k}' for k, v in tpb.CameraAxes.items())})")
    out.camera_axes = request.camera_axes or tpb.CAMERA_AXES_OPENCV
    if request.HasField("world_up"):
        v = request.world_up
        try:
            up = unit_up((v.x, v.y, v.z))
        except ValueError as e:
            raise ServiceError(bad, f"{e} (a direction, any length)") from None
        out.world_up.x, out.world_up.y, out.world_up.z = (float(c) for c in up)
    if request.HasField("floor_height") and not math.isfinite(request.floor_height):
        raise ServiceError(bad, f"floor_height: must be finite metres, "
                           f"got {request.floor_height}")


def check_resumed_limits(cfg: pb.SessionConfig, config: ServerConfig) -> None:
    """``FAILED_PRECONDITION`` when a snapshot's session (``cfg``, as its writer accepted
    it) asks for more than this server's limits allow: replicas whose limits differ (a
    config rolled out to some) must not take sessions they would have refused."""
    lim = config.limits
    over = []
    if cfg.points_per_frame > lim.max_points_per_frame:
        over.append(f"points_per_frame {cfg.points_per_frame} > limits.max_points_per_frame "
                    f"{lim.max_points_per_frame}")
    if cfg.max_points > lim.max_points_per_session:
        over.append(f"max_points {cfg.max_points} > limits.max_points_per_session "
                    f"{lim.max_points_per_session}")
    try:
        k = intrinsics_from_pb(cfg.intrinsics, "intrinsics")
    except WireError:  # restoring the session refuses it, saying so
        k = None
    if k is not None and k.width * k.height > lim.max_frame_pixels:
        over.append(f"{k.width}x{k.height} pixels > limits.max_frame_pixels "
                    f"{lim.max_frame_pixels}")
    need = 0 if k is None else codec.result_bytes(cfg, k, cfg.results.label_image)
    if need > lim.max_message_bytes:
        over.append(f"results of up to {need} bytes > limits.max_message_bytes "
                    f"{lim.max_message_bytes}")
    if over:
        raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                           f"this server's limits are below the session's: {'; '.join(over)}; "
                           "resume it on a replica with the writer's limits")


def segmenter_config(cfg: pb.SessionConfig, k: Intrinsics, config: ServerConfig
                     ) -> SegmenterConfig:
    """The server's segmenter settings with the session's own (``PER_SESSION`` and more)."""
    return replace(
        config.segmenter, points_per_frame=int(cfg.points_per_frame), min_depth=cfg.min_depth,
        max_depth=cfg.max_depth, max_points=int(cfg.max_points), intrinsics=k,
        camera_axes=CAMERA_AXES[cfg.camera_axes],
        world_up=(cfg.world_up.x, cfg.world_up.y, cfg.world_up.z)
        if cfg.HasField("world_up") else None,
        floor_height=cfg.floor_height if cfg.HasField("floor_height") else None,
    )
