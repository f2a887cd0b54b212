"""Warm-up at start-up: one synthetic scan through the frame path before health is SERVING.

The first frame a process steps compiles the numba kernels of the map and the label vote
(about 20 s on the project's 2-core machine with numba's on-disk cache empty; they are
loaded from the cache, about 1 s, on later starts) and lets torch initialise its kernels.
A server that said SERVING before that answered its first client's first frame 10-25x
slower than the rest. :func:`warm_up` runs those once per process, model and segmenter
settings, on two small synthetic frames (the second re-observes the first's points, with
a label image), decoded from the wire as a client's would be, then a map read.
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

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


class WarmUp(NamedTuple):
    seconds: float  # 0.0 when this process was warm already
    point_row_bytes: int  # one map point's per-point arrays with this model and settings


def warm_up(model: FAPCNet, config: ServerConfig) -> WarmUp:
    """Step the synthetic frames; what it took, and what a map point takes at the least."""
    key = f"{model.config.to_dict()}|{model.device}|{config.segmenter}"
    if key in _warmed:
        return WarmUp(0.0, _warmed[key])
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
        codec.step_frame(seg, request, cfg, K, config.limits.max_message_bytes, 0)
    list(codec.map_chunks(seg.map_points(), 1 << 16))
    lo, hi = seg.tree.xyz.min(axis=0), seg.tree.xyz.max(axis=0)
    seg.tree.points_in_box(lo, hi, method="cells")  # the label vote's way in a big map
    seconds = time.perf_counter() - t0
    _warmed[key] = seg.tree.row_bytes(include_slots=True)
    log.info("warm-up done", extra={"seconds": round(seconds, 2)})
    return WarmUp(seconds, _warmed[key])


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
