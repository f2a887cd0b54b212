"""ScanNet ``.sens`` files (SensorData, version 4), read frame by frame from disk.

Layout (little-endian)::

    uint32 version (4); uint64 n + n bytes sensor name
    float32[4][4] intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth
    int32 color_compression (-1 unknown, 0 raw, 1 png, 2 jpeg)
    int32 depth_compression (-1 unknown, 0 raw_ushort, 1 zlib_ushort, 2 occi_ushort)
    uint32 color_width, color_height, depth_width, depth_height; float32 depth_shift
    uint64 num_frames
    per frame: float32[4][4] camera_to_world; uint64 timestamp_color, timestamp_depth (us);
               uint64 color_size, depth_size; color bytes; depth bytes
    (then IMU records, ignored)

Opening a file scans only the 96-byte frame headers (seeking over the images) to build
an offset index; a frame is read and decoded when asked for. A truncated file gives
the complete frames before the damage, then :class:`DatasetError` naming the frame.
"""

from __future__ import annotations

import logging
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np

from fapc.data import _imageio as io
from fapc.data.frame import Frame, Intrinsics
from fapc.data.source import DatasetError, check_position, usable_pose, warn_invalid_poses

logger = logging.getLogger(__name__)

VERSION = 4
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_SUPPORTED_COLOR = ("raw", "png", "jpeg")
_SUPPORTED_DEPTH = ("raw_ushort", "zlib_ushort")
_MATS = struct.Struct("<64f")  # four 4x4 float32 matrices
_TAIL = struct.Struct("<iiIIIIfQ")  # compressions, sizes, depth shift, frame count
_FRAME = struct.Struct("<16f4Q")  # pose, timestamps, byte sizes: 96 bytes


@dataclass(frozen=True)
class SensHeader:
    """The file header of a ``.sens`` file."""

    sensor_name: str
    intrinsic_color: np.ndarray  # (4, 4) float64, colour camera at colour resolution
    extrinsic_color: np.ndarray  # (4, 4) float64
    intrinsic_depth: np.ndarray  # (4, 4) float64, depth camera at depth resolution
    extrinsic_depth: np.ndarray  # (4, 4) float64
    color_compression: str  # one of COLOR_COMPRESSION's values
    depth_compression: str  # one of DEPTH_COMPRESSION's values
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float  # depth units per metre
    num_frames: int  # as declared; a truncated file holds fewer
    size: int  # header bytes, i.e. offset of the first frame


class FrameIndex(NamedTuple):
    """Where each complete frame lies in the file."""

    offsets: np.ndarray  # (N,) int64, byte offset of each frame's colour data
    color_sizes: np.ndarray  # (N,) int64 bytes
    depth_sizes: np.ndarray  # (N,) int64 bytes
    poses: np.ndarray  # (N, 4, 4) float64 camera-to-world as stored (-inf = invalid)
    timestamps: np.ndarray  # (N,) float64 seconds (depth timestamp)


def _read_exact(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise DatasetError(f"file ends inside the {what} (truncated header)", path=path)
    return data


def read_header(f: BinaryIO, path: Path) -> SensHeader:
    """Parse the header at the start of ``f``."""
    (version,) = struct.unpack("<I", _read_exact(f, 4, path, "version"))
    if version != VERSION:
        raise DatasetError(f"unsupported SensorData version {version} (need {VERSION})", path=path)
    (n,) = struct.unpack("<Q", _read_exact(f, 8, path, "sensor name length"))
    if n > 4096:
        raise DatasetError(f"sensor name length {n} is implausible (corrupt header)", path=path)
    name = _read_exact(f, n, path, "sensor name").decode("utf-8", errors="replace")
    mats = np.array(_MATS.unpack(_read_exact(f, _MATS.size, path, "camera matrices")))
    mats = mats.reshape(4, 4, 4).astype(np.float64)
    cc, dc, cw, ch, dw, dh, shift, count = _TAIL.unpack(_read_exact(f, _TAIL.size, path, "sizes"))
    if cc not in COLOR_COMPRESSION or dc not in DEPTH_COMPRESSION:
        raise DatasetError(f"unknown compression types (colour {cc}, depth {dc})", path=path)
    return SensHeader(
        sensor_name=name, intrinsic_color=mats[0], extrinsic_color=mats[1],
        intrinsic_depth=mats[2], extrinsic_depth=mats[3],
        color_compression=COLOR_COMPRESSION[cc], depth_compression=DEPTH_COMPRESSION[dc],
        color_width=cw, color_height=ch, depth_width=dw, depth_height=dh,
        depth_shift=float(shift), num_frames=int(count), size=f.tell(),
    )


def scan_frames(
    f: BinaryIO, header: SensHeader, path: Path
) -> tuple[FrameIndex, DatasetError | None]:
    """Index the frames by reading their headers only; the error says where damage starts."""
    file_size = f.seek(0, 2)
    pos, rows, damage = header.size, [], None
    for i in range(header.num_frames):
        f.seek(pos)
        raw = f.read(_FRAME.size)
        if len(raw) < _FRAME.size:
            damage = DatasetError("file is truncated inside the frame header", path=path, frame=i)
            break
        *pose, ts_color, ts_depth, csize, dsize = _FRAME.unpack(raw)
        end = pos + _FRAME.size + csize + dsize
        if end > file_size:
            damage = DatasetError(
                f"file is truncated inside the frame data (needs {end} bytes, has {file_size})",
                path=path, frame=i,
            )
            break
        rows.append((pos + _FRAME.size, csize, dsize, pose, ts_depth or ts_color))
        pos = end
    index = FrameIndex(
        offsets=np.array([r[0] for r in rows], dtype=np.int64),
        color_sizes=np.array([r[1] for r in rows], dtype=np.int64),
        depth_sizes=np.array([r[2] for r in rows], dtype=np.int64),
        poses=np.array([r[3] for r in rows], dtype=np.float64).reshape(-1, 4, 4),
        timestamps=np.array([r[4] for r in rows], dtype=np.float64) * 1e-6,
    )
    return index, damage


def _decode_color(data: bytes, header: SensHeader, path: Path, frame: int) -> np.ndarray:
    if header.color_compression == "raw":
        shape = (header.color_height, header.color_width, 3)
        if len(data) != int(np.prod(shape)):
            raise DatasetError(f"raw colour has {len(data)} bytes, expected {np.prod(shape)}",
                               path=path, frame=frame)
        return np.frombuffer(data, dtype=np.uint8).reshape(shape).copy()
    return io.decode_color(data, path=path, frame=frame)


def _decode_depth(data: bytes, header: SensHeader, path: Path, frame: int) -> np.ndarray:
    if header.depth_compression == "zlib_ushort":
        try:
            data = zlib.decompress(data)
        except zlib.error as err:
            raise DatasetError(f"depth is corrupt ({err})", path=path, frame=frame) from None
    shape = (header.depth_height, header.depth_width)
    if len(data) != 2 * shape[0] * shape[1]:
        raise DatasetError(f"depth has {len(data)} bytes, expected {2 * shape[0] * shape[1]}",
                           path=path, frame=frame)
    return np.frombuffer(data, dtype="<u2").reshape(shape)


class SensReader:
    """Frames of one ScanNet ``.sens`` file, read from disk one at a time.

    ``len()`` counts the complete frames; ``damage`` is the error of a truncated file
    (``None`` when whole), raised after the last complete frame when iterating.
    """

    # the poses' conventions (fapc.geometry.frames): OpenCV camera axes, world +z up
    camera_axes = "opencv"
    world_up = (0.0, 0.0, 1.0)

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(".sens file is missing", path=self.path)
        with self.path.open("rb") as f:
            self.header = read_header(f, self.path)
            self._check_supported()
            self.index, self.damage = scan_frames(f, self.header, self.path)
        h = self.header
        self.name = self.path.stem
        self.has_labels = False
        self.labels_reason = "a .sens file holds no label images"
        try:
            self.intrinsics = Intrinsics.from_matrix(h.intrinsic_depth, h.depth_width,
                                                     h.depth_height)
        except ValueError as err:
            raise DatasetError(f"intrinsic_depth is unusable ({err})", path=self.path) from None
        self._poses = [usable_pose(p) for p in self.index.poses]
        self._invalid = [i for i, p in enumerate(self._poses) if p is None]
        warn_invalid_poses(str(self.path), self._invalid, len(self))
        if self.damage is not None:
            logger.warning("%s (%d of %d frames readable)", self.damage, len(self), h.num_frames)

    def _check_supported(self) -> None:
        h = self.header
        if h.color_compression not in _SUPPORTED_COLOR:
            raise DatasetError(f"colour compression {h.color_compression!r} is not supported",
                               path=self.path)
        if h.depth_compression not in _SUPPORTED_DEPTH:
            raise DatasetError(f"depth compression {h.depth_compression!r} is not supported",
                               path=self.path)
        if min(h.color_width, h.color_height, h.depth_width, h.depth_height) == 0:
            raise DatasetError("image sizes in the header are zero", path=self.path)
        if not (np.isfinite(h.depth_shift) and h.depth_shift > 0):
            raise DatasetError(f"depth_shift {h.depth_shift} must be positive", path=self.path)

    def invalid_pose_indices(self) -> list[int]:
        """Positions of frames whose stored pose is ``-inf``/NaN or not rigid."""
        return list(self._invalid)

    def __len__(self) -> int:
        return len(self.index.offsets)

    def _read_bytes(self, i: int) -> tuple[bytes, bytes]:
        offset = int(self.index.offsets[i])
        csize, dsize = int(self.index.color_sizes[i]), int(self.index.depth_sizes[i])
        with self.path.open("rb") as f:
            f.seek(offset)
            data = f.read(csize + dsize)
        if len(data) != csize + dsize:  # the file shrank since it was indexed
            raise DatasetError("file is truncated inside the frame data", path=self.path, frame=i)
        return data[:csize], data[csize:]

    def __getitem__(self, i: int) -> Frame:
        if self.damage is not None and len(self) <= i < self.header.num_frames:
            raise self.damage
        j = check_position(i, len(self), self.name)
        color_bytes, depth_bytes = self._read_bytes(j)
        w, h = self.intrinsics.width, self.intrinsics.height
        color = _decode_color(color_bytes, self.header, self.path, j)
        depth = _decode_depth(depth_bytes, self.header, self.path, j)
        return Frame(
            color=io.resize_color(color, w, h),
            depth=depth.astype(np.float32) / np.float32(self.header.depth_shift),
            intrinsics=self.intrinsics,
            pose=self._poses[j],
            timestamp=float(self.index.timestamps[j]),
            index=j,
        )

    def __iter__(self) -> Iterator[Frame]:
        for j in range(len(self)):
            yield self[j]
        if self.damage is not None:
            raise self.damage


def _matrix44(k: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[: k.shape[0], : k.shape[1]] = k
    return m


def _encode_frame(frame: Frame, color: str, depth: str, quality: int, shift: float) -> bytes:
    if color == "raw":
        color_bytes = np.ascontiguousarray(frame.color).tobytes()
    else:
        color_bytes = io.encode_color(frame.color, ".jpg" if color == "jpeg" else ".png", quality)
    units = np.rint(frame.depth.astype(np.float64) * shift)
    if units.max(initial=0) > 65535:
        raise ValueError(f"depth of frame {frame.index} exceeds the uint16 range at shift {shift}")
    depth_bytes = units.astype("<u2").tobytes()
    if depth == "zlib_ushort":
        depth_bytes = zlib.compress(depth_bytes, 6)
    pose = np.full((4, 4), -np.inf) if frame.pose is None else frame.pose
    if frame.timestamp < 0:
        raise ValueError(f"timestamp of frame {frame.index} must be >= 0, got {frame.timestamp}")
    stamp = round(frame.timestamp * 1e6)
    head = _FRAME.pack(*pose.astype(np.float32).reshape(-1), stamp, stamp,
                       len(color_bytes), len(depth_bytes))
    return head + color_bytes + depth_bytes


def _header_bytes(k: Intrinsics, name: str, color: str, depth: str, shift: float) -> bytes:
    inv_color = {v: c for c, v in COLOR_COMPRESSION.items()}
    inv_depth = {v: c for c, v in DEPTH_COMPRESSION.items()}
    encoded = name.encode()
    kk = _matrix44(k.matrix)
    mats = np.stack([kk, np.eye(4), kk, np.eye(4)]).astype(np.float32).reshape(-1)
    return (struct.pack("<IQ", VERSION, len(encoded)) + encoded + _MATS.pack(*mats)
            + _TAIL.pack(inv_color[color], inv_depth[depth], k.width, k.height, k.width,
                         k.height, shift, 0))


def write_sens(
    path: str | Path,
    frames: Iterable[Frame],
    *,
    sensor_name: str = "fapc",
    color_compression: str = "jpeg",
    depth_compression: str = "zlib_ushort",
    jpeg_quality: int = 95,
    depth_shift: float = 1000.0,
) -> int:
    """Write ``frames`` (all with the first frame's intrinsics) as a ``.sens`` file.

    Colour is stored at the depth resolution (``intrinsic_color = intrinsic_depth``),
    poses of ``None`` as ``-inf`` matrices, timestamps in microseconds; no IMU records.
    The frame count in the header is patched in once all frames are written.
    Returns the number of frames written.
    """
    if color_compression not in _SUPPORTED_COLOR:
        raise ValueError(f"color_compression must be one of {_SUPPORTED_COLOR}")
    if depth_compression not in _SUPPORTED_DEPTH:
        raise ValueError(f"depth_compression must be one of {_SUPPORTED_DEPTH}")
    if not depth_shift > 0:
        raise ValueError(f"depth_shift must be positive, got {depth_shift}")
    count, intrinsics = 0, None
    with Path(path).open("wb") as f:
        for frame in frames:
            frame.validate()
            if intrinsics is None:
                intrinsics = frame.intrinsics
                f.write(_header_bytes(intrinsics, sensor_name, color_compression,
                                      depth_compression, depth_shift))
            elif frame.intrinsics != intrinsics:
                raise ValueError(f"frame {frame.index} intrinsics differ from the first frame's")
            f.write(_encode_frame(frame, color_compression, depth_compression, jpeg_quality,
                                  depth_shift))
            count += 1
        if intrinsics is None:
            raise ValueError("frames is empty: a .sens file needs at least one frame")
        f.write(struct.pack("<Q", 0))  # no IMU records
    _patch_frame_count(Path(path), count)
    return count


def _patch_frame_count(path: Path, count: int) -> None:
    with path.open("r+b") as f:
        f.seek(4)
        (n,) = struct.unpack("<Q", f.read(8))
        f.seek(4 + 8 + n + _MATS.size + _TAIL.size - 8)
        f.write(struct.pack("<Q", count))
