"""Warm-up at start-up: two synthetic frames through the frame path before health is SERVING.

The first frame a process steps compiles the numba kernels (about 20 s with numba's cache
empty, 1 s from it) and initialises torch's: served to a client, it was 10-25x slower than
the rest. :func:`warm_up` runs them once per process, model and segmenter settings.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from fapc.data.frame import Intrinsics
from fapc.model import FAPCNet
from fapc.pipeline import OnlineSegmenter
from fapc.server import codec
from fapc.server.config import ServerConfig
from fapc.server.session_config import segmenter_config
from fapc.v1 import service_pb2 as pb
from fapc.v1 import types_pb2 as tpb
from fapc.wire import encode_color, encode_depth, pose_to_pb

log = logging.getLogger(__name__)

WIDTH, HEIGHT = 160, 120  # the synthetic frames: more valid pixels than points_per_frame
K = Intrinsics(140.0, 140.0, (WIDTH - 1) / 2, (HEIGHT - 1) / 2, WIDTH, HEIGHT)
_warmed: dict[str, int] = {}  # warmed up in this process (kernels are per process): row bytes


def warm_up(model: FAPCNet, config: ServerConfig) -> int:
    """Step the synthetic frames; the bytes one map point's arrays take at the least."""
    key = f"{model.config.to_dict()}|{model.device}|{config.segmenter}"
    if key in _warmed:
        return _warmed[key]
    log.info("warming up: two synthetic frames through the pipeline (the first start on a "
             "machine compiles the numba kernels, later ones load them from numba's cache)",
             extra={"device": str(model.device)})
    t0 = time.perf_counter()
    # a session of the server's defaults, made directly: CreateSession's checks are not the
    # warm-up's (a max_message_bytes too small for any result must not stop the start)
    s = config.segmenter
    cfg = pb.SessionConfig(points_per_frame=s.points_per_frame, min_depth=s.min_depth,
                           max_depth=s.max_depth, max_points=config.limits.max_points_per_session,
                           camera_axes=tpb.CAMERA_AXES_OPENCV)  # world up: estimated
    seg = OnlineSegmenter(segmenter_config(cfg, K, config), model=model)
    scale = max(0.001, s.max_depth / 60000)  # metres per depth unit: max_depth fits uint16
    cfg.depth_scale, cfg.results.points = scale, True
    for index in range(2):
        cfg.results.label_image = index == 1  # the second with a label image
        request = _request(index, s.min_depth, s.max_depth, scale)
        codec.step_frame(seg, request, cfg, K, config.limits.max_message_bytes, 0,
                         cfg.results.points)
    list(codec.map_chunks(seg.map_points(), 1 << 16))
    lo, hi = seg.tree.xyz.min(axis=0), seg.tree.xyz.max(axis=0)
    seg.tree.points_in_box(lo, hi, method="cells")  # the label vote's way in a big map
    _warmed[key] = seg.tree.row_bytes(include_slots=True)
    log.info("warm-up done", extra={"seconds": round(time.perf_counter() - t0, 2)})
    return _warmed[key]


def _request(index: int, near: float, far: float, scale: float) -> pb.FrameRequest:
    """A slanted, textured wall in the middle of the depth range; frame 1 moved 2 cm to the
    right. ``scale``: metres per depth unit of the PNG."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    span = far - near
    depth = (near + far) / 2 + span / 8 * (u / WIDTH - 0.5 + (v / HEIGHT - 0.5) / 2)  # (H, W) m
    rgb = np.stack([u * 1.5, v * 2.0, (u + v) % 256], -1).astype(np.uint8)  # (H, W, 3)
    pose = np.eye(4)
    pose[0, 3] = 0.02 * index
    return pb.FrameRequest(index=index, color=encode_color(rgb, "jpeg"),
                           depth=encode_depth(depth, "png", scale=scale), pose=pose_to_pb(pose))
