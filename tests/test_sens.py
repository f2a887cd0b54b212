"""ScanNet .sens files: the project's writer, the lazy reader, the format's layout, damage."""

from __future__ import annotations

import logging
import struct
import zlib

import numpy as np
import pytest

from fapc.data import DatasetError, Frame, FrameSource, Intrinsics, detect_format, open_source
from fapc.data.sens import SensReader, write_sens

K = Intrinsics(40.0, 41.0, 15.5, 11.5, 32, 24)


def _frames(n: int = 4) -> list[Frame]:
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0 : K.height, 0 : K.width]
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * i, -0.2 * i, 1.0]
        depth = (0.4 + 3.0 * rng.random((K.height, K.width))).astype(np.float32)
        depth[:2] = 0.0
        color = np.stack([xx * 7, yy * 9 + i * 10, xx + yy], axis=-1).clip(0, 255)
        out.append(Frame(color=color.astype(np.uint8), depth=depth, intrinsics=K,
                         pose=None if i == 2 else pose, timestamp=10.0 + i / 30, index=i))
    return out


def _check_equal(got: Frame, want: Frame, color_tol: float) -> None:
    got.validate()
    assert got.index == want.index and abs(got.timestamp - want.timestamp) < 1e-6
    assert np.abs(got.depth - want.depth).max() <= 0.0005 + 1e-6
    assert np.abs(got.color.astype(int) - want.color).mean() <= color_tol
    if want.pose is None:
        assert got.pose is None
    else:
        np.testing.assert_allclose(got.pose, want.pose, atol=1e-6)


@pytest.mark.parametrize(("color", "depth", "tol"),
                         [("jpeg", "zlib_ushort", 2.0), ("png", "raw_ushort", 0.0),
                          ("raw", "zlib_ushort", 0.0)])
def test_round_trip(tmp_path, caplog, color, depth, tol):
    frames = _frames()
    path = tmp_path / "scene.sens"
    assert write_sens(path, frames, color_compression=color, depth_compression=depth) == 4
    with caplog.at_level(logging.WARNING):
        reader = SensReader(path)
    assert "1 of 4 frames have no valid pose" in caplog.text
    assert len(reader) == 4 and reader.damage is None and reader.intrinsics == K
    assert reader.invalid_pose_indices() == [2] and not reader.has_labels
    for got, want in zip(reader, frames, strict=True):
        _check_equal(got, want, tol)
    _check_equal(reader[-1], frames[-1], tol)
    assert detect_format(path) == "sens" and len(open_source(path)) == 4


def _spec_file(path, color_rgb, depth_mm, pose, shift=1000.0):
    """A .sens written field by field from the format description (raw colour, zlib depth)."""
    h, w = depth_mm.shape
    k = np.eye(4, dtype=np.float32)
    k[:3, :3] = K.matrix
    name = b"StructureSensor"
    out = struct.pack("<I", 4) + struct.pack("<Q", len(name)) + name
    for m in (k, np.eye(4), k, np.eye(4)):
        out += np.asarray(m, "<f4").tobytes()
    out += struct.pack("<ii", 0, 1) + struct.pack("<IIII", w, h, w, h)
    out += struct.pack("<f", shift) + struct.pack("<Q", 1)
    depth_bytes = zlib.compress(depth_mm.astype("<u2").tobytes())
    out += np.asarray(pose, "<f4").tobytes() + struct.pack("<QQ", 5_000_000, 5_000_001)
    out += struct.pack("<QQ", color_rgb.nbytes, len(depth_bytes))
    out += color_rgb.tobytes() + depth_bytes
    out += struct.pack("<Q", 1) + b"\0" * 40  # an IMU record, which the reader ignores
    path.write_bytes(out)


def test_reads_layout_written_from_the_spec(tmp_path):
    rng = np.random.default_rng(5)
    color = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (K.height, K.width)).astype(np.uint16)
    pose = np.array([[0, -1, 0, 1.0], [1, 0, 0, 2.0], [0, 0, 1, 3.0], [0, 0, 0, 1]])
    _spec_file(tmp_path / "s.sens", color, depth, pose, shift=2000.0)
    reader = SensReader(tmp_path / "s.sens")
    assert reader.header.sensor_name == "StructureSensor"
    frame = reader[0]
    np.testing.assert_array_equal(frame.color, color)
    np.testing.assert_allclose(frame.depth, depth / 2000.0, rtol=1e-6)
    np.testing.assert_allclose(frame.pose, pose)
    assert frame.timestamp == pytest.approx(5.000001)


@pytest.mark.parametrize("cut", [1, 50, 200])
def test_truncated_file_yields_frames_before_damage(tmp_path, caplog, cut):
    frames = _frames()
    path = tmp_path / "cut.sens"
    write_sens(path, frames)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 8 - cut])  # drop the IMU count and part of frame 3
    with caplog.at_level(logging.WARNING):
        reader = SensReader(path)
    assert "truncated" in caplog.text
    assert len(reader) == 3 and reader.header.num_frames == 4
    got = []
    with pytest.raises(DatasetError, match=r"cut\.sens: frame 3: file is truncated"):
        for frame in reader:
            got.append(frame)
    assert [f.index for f in got] == [0, 1, 2]
    with pytest.raises(DatasetError, match="frame 3"):
        reader[3]


def test_corrupt_depth_of_one_frame_names_it(tmp_path):
    frames = _frames()
    path = tmp_path / "bad.sens"
    write_sens(path, frames)
    reader = SensReader(path)
    start = int(reader.index.offsets[1] + reader.index.color_sizes[1])
    data = bytearray(path.read_bytes())
    data[start : start + 6] = b"garbag"
    path.write_bytes(bytes(data))
    _check_equal(reader[2], frames[2], 2.0)
    with pytest.raises(DatasetError, match=r"bad\.sens: frame 1: depth is corrupt"):
        reader[1]


def test_bad_headers(tmp_path):
    path = tmp_path / "x.sens"
    path.write_bytes(struct.pack("<I", 3) + b"\0" * 200)
    with pytest.raises(DatasetError, match="version 3"):
        SensReader(path)
    path.write_bytes(struct.pack("<IQ", 4, 3) + b"abc" + b"\0" * 10)
    with pytest.raises(DatasetError, match="truncated header"):
        SensReader(path)
    with pytest.raises(DatasetError, match="missing"):
        SensReader(tmp_path / "none.sens")
    write_sens(path, _frames(1))
    data = bytearray(path.read_bytes())
    shift_at = 4 + 8 + len(b"fapc") + 256 + 24
    data[shift_at : shift_at + 4] = struct.pack("<f", 0.0)
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"depth_shift 0\.0 must be positive"):
        SensReader(path)
    with pytest.raises(ValueError, match="empty"):
        write_sens(path, [])


def test_reader_is_a_frame_source(tmp_path):
    write_sens(tmp_path / "a.sens", _frames(1))
    assert isinstance(SensReader(tmp_path / "a.sens"), FrameSource)
