"""Fuzz ``FrameRequest`` against a real ``fapc-server`` process: ~10,000 cases of random
bytes (raw messages through a generic stream with identity serializers) and random field
values (shapes, sizes, encodings, NaN, huge integers, JPEG/PNG headers declaring huge
images); then random bytes on every unary call, frame indices around 2^31, 2^32 and 2^63,
and cameras at and beyond the server's max_frame_pixels. The server never dies, another
session is untouched (its map equal, it still streams), and every bad frame gets a clear
status: a REJECTED result (the fuzzed session uses ``frame_errors=report``, so one stream
carries many cases) or a stream that ends with one of the service's statuses and a
message.
"""

from __future__ import annotations

import os
import random
import struct
from collections import Counter

import cv2
import grpc
import numpy as np
import pytest
from _replicas import is_serving, start_replica, stop, wait_ready

from fapc.client import frame_request, session_config
from fapc.data.synthetic import SyntheticScan
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc
from fapc.v1 import types_pb2 as tpb
from fapc.wire import jpeg_size

W, H = 80, 60
HEADER = "x-fapc-session"
RAW_CASES = 3000  # one random-bytes message per stream
FIELD_CASES = 7200  # structured cases, BATCH per stream
BATCH = 240
FRAME_CODES = {grpc.StatusCode.INVALID_ARGUMENT.value[0],
               grpc.StatusCode.FAILED_PRECONDITION.value[0]}
STREAM_CODES = {grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION,
                grpc.StatusCode.NOT_FOUND, grpc.StatusCode.RESOURCE_EXHAUSTED}
HUGE = (0, 1, 2**31 - 1, 2**31, 2**32 - 1)
ODD = (float("nan"), float("inf"), -float("inf"), -1.0, 0.0, 1e308, 5e-324, -0.0)


# ------------------------------------------------------------------ mutations

def _bytes(rng: random.Random, n: int) -> bytes:
    return rng.randbytes(rng.randrange(n))


def _jpeg_declaring(data: bytes, width: int, height: int) -> bytes:
    """The JPEG with its frame header rewritten to declare ``width`` x ``height``."""
    out = bytearray(data)
    pos = 2
    while out[pos + 1] not in (0xC0, 0xC2):
        pos += 2 + struct.unpack(">H", out[pos + 2:pos + 4])[0]
    out[pos + 5:pos + 9] = struct.pack(">HH", height, width)
    return bytes(out)


def _png_declaring(data: bytes, width: int, height: int) -> bytes:
    return data[:16] + struct.pack(">II", width, height) + data[24:]


def _image_mutation(rng: random.Random, image, is_color: bool) -> None:
    kind = rng.randrange(9)
    if kind == 0:
        image.data = _bytes(rng, 3000)
    elif kind == 1:
        image.data = image.data[:rng.randrange(len(image.data) + 1)]
    elif kind == 2:  # a few flipped bytes in the header region (the image data may survive)
        data = bytearray(image.data or b"\0")
        for _ in range(rng.randint(1, 8)):
            data[rng.randrange(min(len(data), 64))] ^= 1 << rng.randrange(8)
        image.data = bytes(data)
    elif kind == 3:
        image.encoding = rng.choice((0, 4, 7, 2**31 - 1, -1 & 0x7FFFFFFF))
    elif kind == 4:  # raw with a random declared shape
        image.encoding = 3 if is_color else 2
        image.width, image.height = rng.choice(HUGE), rng.choice(HUGE)
        image.data = _bytes(rng, 20000)
    elif kind == 5:  # a valid header declaring a huge image (decompression bomb)
        w, h = rng.choice(((30000, 30000), (65535, 65535), (8000, 6000), (W + 1, H)))
        if is_color and image.encoding == tpb.COLOR_ENCODING_JPEG and jpeg_size(image.data):
            image.data = _jpeg_declaring(image.data, w, h)
        elif image.data.startswith(b"\x89PNG"):
            image.data = _png_declaring(image.data, w, h)
        else:
            image.data = b""
    elif kind == 6:
        image.width, image.height = rng.choice(HUGE), rng.choice(HUGE)
        image.data = b""
    elif kind == 7 and not is_color:
        image.scale = rng.choice(ODD)
    else:
        image.Clear()


def mutate(rng: random.Random, template: pb.FrameRequest, index: int) -> pb.FrameRequest:
    """A copy of ``template`` with one or more fields broken (index kept increasing)."""
    msg = pb.FrameRequest()
    msg.CopyFrom(template)
    msg.index = index
    for _ in range(rng.choice((1, 1, 2, 3))):
        target = rng.randrange(6)
        if target == 0:
            _image_mutation(rng, msg.color, True)
        elif target == 1:
            _image_mutation(rng, msg.depth, False)
        elif target == 2:
            del msg.pose.matrix[:]
            n = rng.choice((0, 1, 15, 16, 16, 17, 1000))
            msg.pose.matrix.extend(rng.choice((*ODD, rng.uniform(-1e9, 1e9)))
                                   for _ in range(n))
        elif target == 3:
            k = msg.intrinsics
            k.fx, k.fy, k.cx, k.cy = (rng.choice(ODD) for _ in range(4))
            k.width, k.height = rng.choice(HUGE), rng.choice(HUGE)
        elif target == 4:
            msg.ClearField(rng.choice(("color", "depth", "pose")))
        else:
            msg.timestamp = rng.choice(ODD)
            msg.depth.scale = rng.choice(ODD)
    return msg


def raw_case(rng: random.Random, wire: bytes) -> bytes:
    """Random bytes, or a real frame's encoding with bytes flipped, cut or spliced in."""
    if rng.random() < 0.5:
        return rng.randbytes(rng.randrange(1, 400))
    data = bytearray(wire)
    for _ in range(rng.randint(1, 6)):
        at = rng.randrange(len(data))
        data[at] = rng.randrange(256)
    if rng.random() < 0.3:
        del data[rng.randrange(len(data) // 2, len(data)):]
    if rng.random() < 0.3:
        data += rng.randbytes(rng.randrange(1, 16))
    return bytes(data)


def stream_ender(rng: random.Random, template: pb.FrameRequest, index: int, sid: str
                 ) -> pb.FrameRequest:
    """A last message that must end the stream: a foreign session id."""
    msg = pb.FrameRequest()
    msg.CopyFrom(template)
    msg.index = index
    msg.session_id = rng.choice(("x", sid[::-1], "0" * 32, "\u00e9" * 40))
    return msg


def stale(rng: random.Random, template: pb.FrameRequest, index: int) -> pb.FrameRequest:
    """A frame whose index does not increase: REJECTED, and the stream goes on."""
    msg = pb.FrameRequest()
    msg.CopyFrom(template)
    msg.index = rng.randrange(index)
    return msg


# ------------------------------------------------------------------ checks

def check_results(results: list[pb.FrameResult], tally: Counter) -> None:
    for result in results:
        tally[pb.FrameStatus.Name(result.status)] += 1
        if result.status == pb.FRAME_STATUS_REJECTED:
            assert result.error.code in FRAME_CODES, result.error
            assert len(result.error.message) > 5, result.error


def run_stream(stub, sid: str, requests: list, tally: Counter) -> grpc.StatusCode | None:
    """Send ``requests`` on one stream; the status it ended with (None = OK)."""
    results: list = []
    try:
        for result in stub(iter(requests), metadata=((HEADER, sid),), timeout=120):
            results.append(result if isinstance(result, pb.FrameResult)
                           else pb.FrameResult.FromString(result))
    except grpc.RpcError as e:
        assert e.code() in STREAM_CODES, (e.code(), e.details())
        assert e.details(), e.code()
        check_results(results, tally)
        tally[e.code().name] += 1
        return e.code()
    check_results(results, tally)
    return None


def whole_map(stub, sid: str) -> dict[str, bytes]:
    chunks = list(stub.GetMap(pb.GetMapRequest(session_id=sid), metadata=((HEADER, sid),)))
    return {name: b"".join(getattr(c, name).data for c in chunks)
            for name in ("xyz", "color", "labels", "confidence", "observations")}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    replica = start_replica(tmp_path_factory.mktemp("fuzz"), "server",
                            ("--workers", "2", "--set", "limits.max_message_bytes=1048576"))
    try:
        wait_ready(replica)
        yield replica
    finally:
        stop(replica.process)


def test_fuzzed_frames_get_clear_statuses_and_leave_other_sessions_alone(server):
    rng = random.Random(20200614)
    frames = list(SyntheticScan(8, num_frames=3, width=W, height=H))
    template = frame_request(frames[0], encoding="jpeg", depth_encoding="png")
    template.intrinsics.CopyFrom(tpb.CameraIntrinsics(
        fx=frames[0].intrinsics.fx, fy=frames[0].intrinsics.fy, cx=frames[0].intrinsics.cx,
        cy=frames[0].intrinsics.cy, width=W, height=H))
    with grpc.insecure_channel(server.target, options=[
            ("grpc.max_send_message_length", 64 << 20)]) as channel:
        stub = pb_grpc.SegmentationServiceStub(channel)
        raw = channel.stream_stream("/fapc.v1.SegmentationService/StreamFrames")  # bytes
        cfg = session_config(frames[0].intrinsics, points_per_frame=64)
        victim = stub.CreateSession(cfg).session_id
        first = list(stub.StreamFrames(iter([frame_request(f) for f in frames[:2]]),
                                       metadata=((HEADER, victim),)))
        assert [r.status for r in first] == [pb.FRAME_STATUS_PROCESSED] * 2
        before = whole_map(stub, victim)
        assert before["xyz"]  # a map to compare, not two empty ones
        fuzzed = stub.CreateSession(session_config(frames[0].intrinsics, points_per_frame=64,
                                                   frame_errors="report")).session_id
        tally: Counter = Counter()
        wire = template.SerializeToString()
        for _ in range(RAW_CASES):
            run_stream(raw, fuzzed, [raw_case(rng, wire)], tally)
        assert sum(tally.values()) == RAW_CASES, tally  # one answer each: a result or a status
        index = 1 << 20  # above anything a random message could have fused
        for start in range(0, FIELD_CASES, BATCH):
            batch = [mutate(rng, template, index + i) for i in range(BATCH)]
            batch.insert(rng.randrange(1, BATCH + 1), stale(rng, template, index))
            index += BATCH
            if start // BATCH % 3 == 0:
                batch.append(stream_ender(rng, template, index, fuzzed))
            elif start // BATCH % 3 == 1:  # over the server's message limit
                big = pb.FrameRequest()
                big.CopyFrom(template)
                big.index, big.color.data = index, os.urandom(2 << 20)
                batch.append(big)
            ended = run_stream(stub.StreamFrames, fuzzed, batch, tally)
            assert (ended is None) == (start // BATCH % 3 == 2), (start, ended)
            index += 1
        assert tally["FRAME_STATUS_REJECTED"] > FIELD_CASES * 0.8, tally
        # the server is alive and the other session is exactly as it was, and streams
        assert server.process.poll() is None and is_serving(server.target)
        assert whole_map(stub, victim) == before
        more = list(stub.StreamFrames(iter([frame_request(frames[2])]),
                                      metadata=((HEADER, victim),)))
        assert [r.status for r in more] == [pb.FRAME_STATUS_PROCESSED]
        assert stub.GetSession(pb.SessionRef(session_id=fuzzed)).frames_rejected > 0


UNARY = {"CreateSession": "uu", "GetSession": "uu", "CloseSession": "uu",
         "ListSessions": "uu", "GetServerInfo": "uu", "ResumeSession": "uu", "GetMap": "us"}
UNARY_CODES = {grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
               grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.FAILED_PRECONDITION}
INDICES = sorted({base + d for base in (2**31, 2**32, 2**63) for d in (-1, 0, 1)} | {2**64 - 1})
MAX_FRAME_PIXELS = 1920 * 1440  # the server's default limits.max_frame_pixels


def unary_code(channel, method: str, data: bytes) -> grpc.StatusCode:
    """The status of ``method`` sent ``data`` as its request (OK when it answered)."""
    path = f"/fapc.v1.SegmentationService/{method}"
    try:
        if UNARY[method] == "us":
            list(channel.unary_stream(path)(data, timeout=60))
        else:
            channel.unary_unary(path)(data, timeout=60)
    except grpc.RpcError as e:
        assert e.code() in UNARY_CODES and e.details(), (method, data, e.code(), e.details())
        return e.code()
    return grpc.StatusCode.OK


def test_fuzzed_unary_calls_indices_and_camera_sizes_get_clear_statuses(server):
    """Bytes on every unary call: never UNKNOWN (``ff ff ff 0f``, no protobuf at all, is
    INVALID_ARGUMENT everywhere). Frame indices at and around 2^31, 2^32 and 2^63, pose
    valid or not: INVALID_ARGUMENT above 2^31 - 1, and the session (and every listing of
    it) works on. Cameras at the server's max_frame_pixels and beyond it."""
    rng = random.Random(20)
    frames = list(SyntheticScan(9, num_frames=2, width=W, height=H))
    with grpc.insecure_channel(server.target) as channel:
        stub = pb_grpc.SegmentationServiceStub(channel)
        before = {x.session_id for x in stub.ListSessions(pb.ListSessionsRequest()).sessions}
        for method in UNARY:
            assert unary_code(channel, method, b"\xff\xff\xff\x0f") == \
                grpc.StatusCode.INVALID_ARGUMENT, method
            for _ in range(150):
                unary_code(channel, method, rng.randbytes(rng.randrange(1, 200)))
        for opened in stub.ListSessions(pb.ListSessionsRequest()).sessions:
            if opened.session_id not in before:  # made by random bytes that parsed
                stub.CloseSession(pb.SessionRef(session_id=opened.session_id))
        sid = stub.CreateSession(session_config(frames[0].intrinsics, points_per_frame=64,
                                                frame_errors="report")).session_id
        requests = []
        for index in INDICES:
            for invalid_pose in (False, True):
                msg = frame_request(frames[0], session_id=sid)
                msg.index = index
                if invalid_pose:
                    msg.pose.Clear()
                    msg.pose.invalid = True
                requests.append(msg)
        results = list(stub.StreamFrames(iter(requests), metadata=((HEADER, sid),)))
        assert len(results) == len(requests)
        for result in results:
            if result.index < 2**31:
                assert result.status != pb.FRAME_STATUS_REJECTED or result.index == 2**31 - 1
                continue
            assert result.status == pb.FRAME_STATUS_REJECTED, result.index
            assert result.error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
        info = stub.GetSession(pb.SessionRef(session_id=sid))
        assert info.last_frame_index == 2**31 - 1
        assert sid in {x.session_id for x in stub.ListSessions(pb.ListSessionsRequest()).sessions}
        stub.CloseSession(pb.SessionRef(session_id=sid))
        for w, h in ((1920, 1440), (1, MAX_FRAME_PIXELS), (1921, 1440), (1440, 1921),
                     (1, MAX_FRAME_PIXELS + 1), (30000, 30000), (65535, 65535),
                     (2**32 - 1, 2**32 - 1)):
            cfg = session_config(frames[0].intrinsics, points_per_frame=64)
            cfg.intrinsics.width, cfg.intrinsics.height = w, h
            try:
                made = stub.CreateSession(cfg).session_id
            except grpc.RpcError as e:
                assert w * h > MAX_FRAME_PIXELS, (w, h)
                assert e.code() == grpc.StatusCode.INVALID_ARGUMENT
                assert f"max_frame_pixels {MAX_FRAME_PIXELS}" in e.details()
                continue
            assert w * h <= MAX_FRAME_PIXELS, (w, h)
            stub.CloseSession(pb.SessionRef(session_id=made))
        assert server.process.poll() is None and is_serving(server.target)


@pytest.mark.parametrize("progressive", [False, True])
def test_jpeg_size_reads_what_the_decoder_decodes(progressive):
    rng = np.random.default_rng(3)
    for w, h in [(1, 1), (7, 3), (80, 60), (333, 17), (640, 480), (17, 900)]:
        image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        _, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
        data = buf.tobytes()
        decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)  # the slow reference: decode it
        assert jpeg_size(data) == (decoded.shape[1], decoded.shape[0]) == (w, h)
        assert jpeg_size(_jpeg_declaring(data, 30000, 20000)) == (30000, 20000)
    assert jpeg_size(b"") is None and jpeg_size(b"\xff\xd8\xff\xda\x00\x02") is None
    assert jpeg_size(b"\x89PNG\r\n\x1a\n" + bytes(30)) is None
