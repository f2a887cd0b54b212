"""Wire codecs of the gRPC contract (``proto/fapc/v1``), shared by server and client.

Numpy arrays <-> ``fapc.v1.Array`` (little-endian bytes with dtype and shape), images
<-> ``ColorImage``/``DepthImage``/``LabelImage``, poses and intrinsics. Decoders raise
:class:`WireError` (a ``ValueError``) whose message names the field; they never trust a
declared size before checking it against the bytes.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from fapc.data.frame import Intrinsics
from fapc.geometry.frames import WorldInfo
from fapc.v1 import service_pb2 as pb
from fapc.v1 import types_pb2 as tpb

_DTYPES: dict[int, np.dtype] = {
    tpb.DTYPE_UINT8: np.dtype("<u1"),
    tpb.DTYPE_UINT16: np.dtype("<u2"),
    tpb.DTYPE_INT32: np.dtype("<i4"),
    tpb.DTYPE_INT64: np.dtype("<i8"),
    tpb.DTYPE_FLOAT16: np.dtype("<f2"),
    tpb.DTYPE_FLOAT32: np.dtype("<f4"),
    tpb.DTYPE_FLOAT64: np.dtype("<f8"),
}
_CODES = {dt.newbyteorder("=").kind + str(dt.itemsize): code for code, dt in _DTYPES.items()}

# request metadata naming the session a call is for: the server reads it, a proxy routes
# on it (consistent hashing), the client sends it
SESSION_HEADER = "x-fapc-session"
DEFAULT_DEPTH_SCALE = 0.001  # metres per depth unit when a frame and its session say nothing
MAX_FRAME_INDEX = 2**31 - 1  # FrameRequest.index at most: the map records frames as int32
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RSTn: markers without a length
_JPEG_SOS, _JPEG_EOI = 0xDA, 0xD9


class WireError(ValueError):
    """A message field cannot be decoded; ``field`` is its dotted path."""

    def __init__(self, field: str, problem: str):
        self.field = field
        super().__init__(f"{field}: {problem}")


# ---------------------------------------------------------------- arrays


def array_to_pb(values: np.ndarray) -> tpb.Array:
    """Any numpy array of a supported dtype -> ``Array`` (little-endian, C order)."""
    values = np.asarray(values)
    code = _CODES.get(values.dtype.kind + str(values.dtype.itemsize))
    if code is None:
        raise TypeError(f"array dtype {values.dtype} has no wire dtype")
    data = np.ascontiguousarray(values, dtype=_DTYPES[code]).tobytes()
    return tpb.Array(dtype=code, shape=list(values.shape), data=data)


def array_from_pb(msg: tpb.Array, field: str, dtype: np.dtype | None = None) -> np.ndarray:
    """``Array`` -> numpy array in native byte order (a copy; safe to keep).

    Args:
        dtype: the dtype the field must have (``None`` = any).
    """
    if msg.dtype not in _DTYPES:
        raise WireError(field, f"unknown dtype {msg.dtype}")
    wire = _DTYPES[msg.dtype]
    if dtype is not None and wire.newbyteorder("=") != np.dtype(dtype):
        raise WireError(field, f"dtype must be {np.dtype(dtype)}, got {wire.newbyteorder('=')}")
    shape = tuple(int(s) for s in msg.shape)
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if len(msg.data) != count * wire.itemsize:
        raise WireError(field, f"{len(msg.data)} bytes do not hold shape {shape} of {wire}")
    return np.frombuffer(msg.data, dtype=wire).astype(wire.newbyteorder("="), copy=True).reshape(
        shape
    )


# ---------------------------------------------------------------- cameras and poses


def intrinsics_to_pb(k: Intrinsics) -> tpb.CameraIntrinsics:
    return tpb.CameraIntrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height)


def intrinsics_from_pb(msg: tpb.CameraIntrinsics, field: str) -> Intrinsics:
    """``CameraIntrinsics`` -> :class:`Intrinsics`; ``WireError`` naming the bad value."""
    try:
        return Intrinsics(msg.fx, msg.fy, msg.cx, msg.cy, int(msg.width), int(msg.height))
    except ValueError as e:
        raise WireError(field, str(e)) from None


def pose_to_pb(pose: np.ndarray | None) -> tpb.Pose:
    """(4, 4) camera-to-world, or ``None``/non-finite = marked invalid."""
    if pose is None or not np.all(np.isfinite(pose)):
        return tpb.Pose(invalid=True)
    return tpb.Pose(matrix=np.asarray(pose, dtype=np.float64).reshape(16).tolist())


def pose_from_pb(msg: tpb.Pose, field: str) -> np.ndarray | None:
    """``Pose`` -> (4, 4) float64 or ``None`` when marked invalid.

    Only the shape is checked here; finiteness and rigidity are the frame validator's.
    """
    if msg.invalid:
        return None
    if len(msg.matrix) != 16:
        raise WireError(f"{field}.matrix", f"must hold 16 values, got {len(msg.matrix)}")
    return np.array(msg.matrix, dtype=np.float64).reshape(4, 4)


# ---------------------------------------------------------------- images


_SOURCES = {"given": tpb.WORLD_SOURCE_GIVEN, "estimated": tpb.WORLD_SOURCE_ESTIMATED,
            "prior": tpb.WORLD_SOURCE_PRIOR}


def world_to_pb(info: WorldInfo) -> tpb.WorldFrame:
    """A scan's world up and floor (``OnlineSegmenter.world_info``) as a message."""
    msg = tpb.WorldFrame(up_fixed=info.up_fixed)
    if info.up is not None:
        msg.up.x, msg.up.y, msg.up.z = info.up
        msg.up_source = _SOURCES[info.up_source]
    if info.floor_height is not None:
        msg.floor_height = info.floor_height
        msg.floor_source = _SOURCES[info.floor_source]
    return msg


def world_from_pb(msg: tpb.WorldFrame) -> WorldInfo:
    names = {v: k for k, v in _SOURCES.items()}
    return WorldInfo(
        up=(msg.up.x, msg.up.y, msg.up.z) if msg.HasField("up") else None,
        up_source=names.get(msg.up_source, "estimated"), up_fixed=msg.up_fixed,
        floor_height=msg.floor_height if msg.HasField("floor_height") else None,
        floor_source=names.get(msg.floor_source, "prior"),
    )


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG header, without decoding; ``None`` if not a PNG."""
    if len(data) < 24 or not data.startswith(_PNG_MAGIC) or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header (SOFn), without decoding; ``None`` when
    the bytes are not a JPEG or no frame header comes before the scan data."""
    if not data.startswith(b"\xff\xd8"):
        return None
    pos, end = 2, len(data)
    while pos + 4 <= end:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
        elif marker in _JPEG_STANDALONE:
            pos += 2
        elif marker in (_JPEG_SOS, _JPEG_EOI):
            return None
        else:
            (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
            if length < 2 or (marker in _JPEG_SOF and pos + 9 > end):
                return None
            if marker in _JPEG_SOF:
                height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
                return width, height
            pos += 2 + length
    return None


def encode_color(rgb: np.ndarray, encoding: str = "jpeg", quality: int = 90) -> tpb.ColorImage:
    """(H, W, 3) uint8 RGB -> ``ColorImage``; ``encoding`` is jpeg, png or raw."""
    h, w = rgb.shape[:2]
    if encoding == "raw":
        data = np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()
        return tpb.ColorImage(encoding=tpb.COLOR_ENCODING_RAW_RGB8, data=data, width=w, height=h)
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        code = tpb.COLOR_ENCODING_JPEG
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        code = tpb.COLOR_ENCODING_PNG
    else:
        raise ValueError(f"encoding must be 'jpeg', 'png' or 'raw', got {encoding!r}")
    if not ok:
        raise ValueError(f"colour image could not be encoded as {encoding}")
    return tpb.ColorImage(encoding=code, data=buf.tobytes(), width=w, height=h)


def _check_size(field: str, got: tuple[int, int], msg_w: int, msg_h: int) -> None:
    if (msg_w or msg_h) and (msg_w, msg_h) != got:
        raise WireError(field, f"declared {msg_w}x{msg_h} but the image is {got[0]}x{got[1]}")


def _check_expected(field: str, got: tuple[int, int], expect: tuple[int, int] | None) -> None:
    if expect is not None and got != expect:
        raise WireError(
            field, f"resolution {got[0]}x{got[1]} does not match the session's "
            f"{expect[0]}x{expect[1]}"
        )


def decode_color(
    msg: tpb.ColorImage, field: str = "color", expect: tuple[int, int] | None = None
) -> np.ndarray:
    """``ColorImage`` -> (H, W, 3) uint8 RGB.

    Args:
        expect: (width, height) the image must have; a PNG's or JPEG's header is checked
            before decoding, so a small file cannot expand into a huge image (a JPEG of a
            few hundred bytes can declare 30000 x 30000 pixels, which ``cv2.imdecode``
            allocates before it finds the data truncated).
    """
    if not msg.data:
        raise WireError(field, "is missing (no image data)")
    if msg.encoding == tpb.COLOR_ENCODING_RAW_RGB8:
        w, h = int(msg.width), int(msg.height)
        if w * h * 3 != len(msg.data) or w == 0:
            raise WireError(field, f"{len(msg.data)} raw bytes do not hold {w}x{h}x3 RGB")
        _check_expected(field, (w, h), expect)
        return np.frombuffer(msg.data, dtype=np.uint8).reshape(h, w, 3).copy()
    if msg.encoding == tpb.COLOR_ENCODING_PNG:
        size = png_size(msg.data)
        if size is None:
            raise WireError(field, "is not a PNG file (bad signature or header)")
        _check_expected(field, size, expect)
    elif msg.encoding == tpb.COLOR_ENCODING_JPEG:
        size = jpeg_size(msg.data)
        if size is None:
            raise WireError(field, "corrupt JPEG (no frame header before the scan data)")
        _check_expected(field, size, expect)
    else:
        raise WireError(f"{field}.encoding", f"unknown colour encoding {msg.encoding}")
    name = "PNG" if msg.encoding == tpb.COLOR_ENCODING_PNG else "JPEG"
    bgr = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise WireError(field, f"corrupt {name} (cannot be decoded)")
    got = (bgr.shape[1], bgr.shape[0])
    _check_size(field, got, msg.width, msg.height)
    _check_expected(field, got, expect)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def depth_units(depth_m: np.ndarray, scale: float) -> np.ndarray:
    """(H, W) float32 metres -> (H, W) uint16 units of ``scale`` metres; out of range = 0."""
    units = np.rint(np.nan_to_num(depth_m, nan=0.0, posinf=0.0) / scale)
    units[(units < 0) | (units > 65535)] = 0
    return units.astype(np.uint16)


def encode_depth(
    depth_m: np.ndarray, encoding: str = "png", scale: float = DEFAULT_DEPTH_SCALE
) -> tpb.DepthImage:
    """(H, W) float32 metres -> ``DepthImage`` (16-bit PNG or raw uint16) with its scale."""
    units = depth_units(depth_m, scale)
    h, w = units.shape
    if encoding == "raw":
        data = units.astype("<u2").tobytes()
        return tpb.DepthImage(
            encoding=tpb.DEPTH_ENCODING_RAW_UINT16, data=data, width=w, height=h, scale=scale
        )
    if encoding != "png":
        raise ValueError(f"depth encoding must be 'png' or 'raw', got {encoding!r}")
    ok, buf = cv2.imencode(".png", units, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("depth image could not be encoded as PNG")
    return tpb.DepthImage(
        encoding=tpb.DEPTH_ENCODING_PNG16, data=buf.tobytes(), width=w, height=h, scale=scale
    )


def decode_depth(
    msg: tpb.DepthImage,
    default_scale: float,
    field: str = "depth",
    expect: tuple[int, int] | None = None,
) -> np.ndarray:
    """``DepthImage`` -> (H, W) float32 metres (0 = no reading)."""
    if not msg.data:
        raise WireError(field, "is missing (no image data)")
    scale = msg.scale or default_scale
    if not np.isfinite(scale) or scale <= 0:
        raise WireError(f"{field}.scale", f"must be a positive number of metres, got {scale}")
    if msg.encoding == tpb.DEPTH_ENCODING_RAW_UINT16:
        w, h = int(msg.width), int(msg.height)
        if w * h * 2 != len(msg.data) or w == 0:
            raise WireError(field, f"{len(msg.data)} raw bytes do not hold {w}x{h} uint16")
        _check_expected(field, (w, h), expect)
        units = np.frombuffer(msg.data, dtype="<u2").reshape(h, w)
    elif msg.encoding == tpb.DEPTH_ENCODING_PNG16:
        units = _decode_png16(msg, field, expect)
    else:
        raise WireError(f"{field}.encoding", f"unknown depth encoding {msg.encoding}")
    return (units.astype(np.float64) * scale).astype(np.float32)


def _decode_png16(msg: tpb.DepthImage, field: str, expect: tuple[int, int] | None) -> np.ndarray:
    size = png_size(msg.data)
    if size is None:
        raise WireError(field, "is not a PNG file (bad signature or header)")
    _check_expected(field, size, expect)
    units = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if units is None:
        raise WireError(field, "corrupt PNG (cannot be decoded)")
    if units.ndim != 2 or units.dtype != np.uint16:
        raise WireError(
            field, f"PNG must be single-channel 16-bit, got shape {units.shape} {units.dtype}"
        )
    _check_size(field, (units.shape[1], units.shape[0]), msg.width, msg.height)
    return units


def encode_label_image(labels: np.ndarray) -> pb.LabelImage:
    """(H, W) uint8 class per pixel (255 = none) -> ``LabelImage`` (8-bit PNG)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(labels, dtype=np.uint8))
    if not ok:
        raise ValueError("label image could not be encoded as PNG")
    h, w = labels.shape
    return pb.LabelImage(png=buf.tobytes(), width=w, height=h)


def decode_label_image(msg: pb.LabelImage, field: str = "label_image") -> np.ndarray:
    """``LabelImage`` -> (H, W) uint8 class per pixel (255 = none)."""
    image = cv2.imdecode(np.frombuffer(msg.png, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2 or image.dtype != np.uint8:
        raise WireError(field, "is not an 8-bit single-channel PNG")
    return image
