"""The contract: committed code matches proto/, every element is documented, and the
wire codecs round-trip and refuse malformed input with the field's name."""

from __future__ import annotations

import filecmp
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from fapc import wire
from fapc.v1 import types_pb2 as tpb

ROOT = Path(__file__).resolve().parents[1]
PROTOS = sorted((ROOT / "proto" / "fapc").rglob("*.proto"))  # ours; grpc/health is gRPC's


def test_regenerating_the_proto_changes_nothing(tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from gen_proto import generate
    finally:
        sys.path.pop(0)
    generate(tmp_path)
    fresh = sorted((tmp_path / "fapc" / "v1").iterdir())
    assert {p.name for p in fresh} >= {"service_pb2.py", "service_pb2_grpc.py", "types_pb2.py"}
    for path in fresh:
        committed = ROOT / "fapc" / "v1" / path.name
        assert committed.exists(), f"{path.name} is not committed"
        assert filecmp.cmp(path, committed, shallow=False), f"{path.name} is stale"


# a field, an enum value, a message/enum/service or an rpc
_DECL = re.compile(r"^\s*(?:(?:optional|repeated)\s+)?(?:[\w.<>, ]+\s+\w+\s*=\s*\d+;|"
                   r"\w+\s*=\s*\d+;|(?:message|enum|service)\s+\w+\s*\{|rpc\s+\w+)")


@pytest.mark.parametrize("path", PROTOS, ids=lambda p: p.name)
def test_every_element_of_the_contract_is_documented(path):
    lines = path.read_text().splitlines()
    undocumented = [
        line.strip() for i, line in enumerate(lines)
        if _DECL.match(line) and not lines[i - 1].strip().startswith("//")
        and not line.strip().endswith("{}")  # empty request messages say so above
    ]
    assert not undocumented, f"{path.name}: no comment above {undocumented}"
    assert "package fapc.v1;" in lines


@pytest.mark.parametrize("dtype", ["u1", "<u2", "<i4", "<i8", "<f2", "<f4", "<f8"])
@pytest.mark.parametrize("shape", [(0,), (5,), (3, 4), (2, 3, 0)])
def test_arrays_round_trip_as_little_endian_bytes(dtype, shape):
    values = (np.arange(int(np.prod(shape))) % 97).astype(dtype).reshape(shape)
    msg = wire.array_to_pb(values)
    assert list(msg.shape) == list(shape) and len(msg.data) == values.nbytes
    out = wire.array_from_pb(msg, "field")
    assert out.dtype == np.dtype(dtype).newbyteorder("=") and np.array_equal(out, values)
    big_endian = values.astype(np.dtype(dtype).newbyteorder(">"))
    assert wire.array_to_pb(big_endian).data == msg.data  # always little-endian on the wire


def test_array_decoding_names_the_field():
    msg = wire.array_to_pb(np.zeros((4, 3), np.float32))
    with pytest.raises(wire.WireError, match="xyz: dtype must be int64"):
        wire.array_from_pb(msg, "xyz", np.int64)
    msg.data = msg.data[:-1]
    with pytest.raises(wire.WireError, match=r"xyz: 47 bytes do not hold shape \(4, 3\)"):
        wire.array_from_pb(msg, "xyz")
    with pytest.raises(wire.WireError, match="unknown dtype"):
        wire.array_from_pb(tpb.Array(dtype=0, shape=[1], data=b"x"), "labels")


@pytest.fixture(scope="module")
def rgb():
    y, x = np.mgrid[0:60, 0:80]
    return np.stack([x * 3, y * 4, (x + y) * 2], -1).astype(np.uint8)


@pytest.mark.parametrize("encoding,tolerance", [("jpeg", 12.0), ("png", 0.0), ("raw", 0.0)])
def test_colour_round_trips(rgb, encoding, tolerance):
    msg = wire.encode_color(rgb, encoding)
    out = wire.decode_color(msg, "color", expect=(80, 60))
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - rgb).mean() <= tolerance
    if encoding == "jpeg":
        assert msg.data.startswith(b"\xff\xd8")  # a real JPEG file


@pytest.mark.parametrize("encoding", ["png", "raw"])
def test_depth_round_trips_within_half_a_unit(encoding):
    depth = np.random.default_rng(0).uniform(0.3, 6.0, (60, 80)).astype(np.float32)
    depth[0, :10] = 0.0
    msg = wire.encode_depth(depth, encoding, scale=0.001)
    out = wire.decode_depth(msg, default_scale=0.25, field="depth", expect=(80, 60))
    assert np.abs(out - depth).max() <= 0.0005 + 1e-6
    assert np.all(out[0, :10] == 0)
    msg.scale = 0.0  # falls back to the session's scale
    assert wire.decode_depth(msg, 0.002).max() == pytest.approx(2 * out.max(), rel=1e-6)


def test_depth_out_of_range_becomes_no_reading():
    depth = np.array([[1.0, 70.0, np.nan, -1.0]], np.float32)
    units = wire.depth_units(depth, 0.001)
    assert units.tolist() == [[1000, 0, 0, 0]]


def test_images_are_checked_before_decoding(rgb):
    png = wire.encode_color(rgb, "png")
    assert wire.png_size(png.data) == (80, 60)
    with pytest.raises(wire.WireError, match="color: resolution 80x60 does not match the "
                                             "session's 160x120"):
        wire.decode_color(png, "color", expect=(160, 120))
    # a tiny PNG declaring a huge image is refused from its header, not decoded
    _, bomb = cv2.imencode(".png", np.zeros((4000, 4000), np.uint16))
    msg = tpb.DepthImage(encoding=tpb.DEPTH_ENCODING_PNG16, data=bomb.tobytes())
    with pytest.raises(wire.WireError, match="4000x4000"):
        wire.decode_depth(msg, 0.001, "depth", expect=(80, 60))


@pytest.mark.parametrize("mutate,match", [
    (lambda m: setattr(m, "data", b"not an image at all"), "color: corrupt JPEG"),
    (lambda m: setattr(m, "data", b""), "color: is missing"),
    (lambda m: setattr(m, "encoding", 0), "color.encoding: unknown"),
    (lambda m: (setattr(m, "encoding", tpb.COLOR_ENCODING_RAW_RGB8), setattr(m, "width", 7)),
     "raw bytes do not hold 7x60x3"),
    (lambda m: setattr(m, "width", 81), "declared 81x60 but the image is 80x60"),
])
def test_bad_colour_names_the_field(rgb, mutate, match):
    msg = wire.encode_color(rgb, "jpeg")
    mutate(msg)
    with pytest.raises(wire.WireError, match=match):
        wire.decode_color(msg, "color")


def test_bad_depth_names_the_field(rgb):
    eight_bit = cv2.imencode(".png", rgb[..., 0])[1].tobytes()
    msg = tpb.DepthImage(encoding=tpb.DEPTH_ENCODING_PNG16, data=eight_bit)
    with pytest.raises(wire.WireError, match="depth: PNG must be single-channel 16-bit"):
        wire.decode_depth(msg, 0.001)
    msg = wire.encode_depth(np.ones((60, 80), np.float32))
    msg.scale = -1.0
    with pytest.raises(wire.WireError, match=r"depth\.scale"):
        wire.decode_depth(msg, 0.001)


def test_pose_marked_invalid_or_kept_exactly():
    pose = np.eye(4)
    pose[:3, 3] = [1.5, -2.0, 0.25]
    assert np.array_equal(wire.pose_from_pb(wire.pose_to_pb(pose), "pose"), pose)
    for bad in (None, np.full((4, 4), -np.inf)):
        msg = wire.pose_to_pb(bad)
        assert msg.invalid and wire.pose_from_pb(msg, "pose") is None
    with pytest.raises(wire.WireError, match=r"pose\.matrix: must hold 16 values, got 3"):
        wire.pose_from_pb(tpb.Pose(matrix=[1, 2, 3]), "pose")


def test_label_image_round_trips():
    labels = (np.arange(60 * 80) % 21).astype(np.uint8).reshape(60, 80)
    labels[labels == 20] = 255
    msg = wire.encode_label_image(labels)
    assert (msg.width, msg.height) == (80, 60)
    assert np.array_equal(wire.decode_label_image(msg), labels)
