from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    DTYPE_UINT8: _ClassVar[DType]
    DTYPE_UINT16: _ClassVar[DType]
    DTYPE_INT32: _ClassVar[DType]
    DTYPE_INT64: _ClassVar[DType]
    DTYPE_FLOAT16: _ClassVar[DType]
    DTYPE_FLOAT32: _ClassVar[DType]
    DTYPE_FLOAT64: _ClassVar[DType]

class ColorEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    COLOR_ENCODING_UNSPECIFIED: _ClassVar[ColorEncoding]
    COLOR_ENCODING_JPEG: _ClassVar[ColorEncoding]
    COLOR_ENCODING_PNG: _ClassVar[ColorEncoding]
    COLOR_ENCODING_RAW_RGB8: _ClassVar[ColorEncoding]

class DepthEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DEPTH_ENCODING_UNSPECIFIED: _ClassVar[DepthEncoding]
    DEPTH_ENCODING_PNG16: _ClassVar[DepthEncoding]
    DEPTH_ENCODING_RAW_UINT16: _ClassVar[DepthEncoding]

class CameraAxes(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CAMERA_AXES_UNSPECIFIED: _ClassVar[CameraAxes]
    CAMERA_AXES_OPENCV: _ClassVar[CameraAxes]
    CAMERA_AXES_OPENGL: _ClassVar[CameraAxes]

class WorldSource(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    WORLD_SOURCE_UNSPECIFIED: _ClassVar[WorldSource]
    WORLD_SOURCE_GIVEN: _ClassVar[WorldSource]
    WORLD_SOURCE_ESTIMATED: _ClassVar[WorldSource]
    WORLD_SOURCE_PRIOR: _ClassVar[WorldSource]
DTYPE_UNSPECIFIED: DType
DTYPE_UINT8: DType
DTYPE_UINT16: DType
DTYPE_INT32: DType
DTYPE_INT64: DType
DTYPE_FLOAT16: DType
DTYPE_FLOAT32: DType
DTYPE_FLOAT64: DType
COLOR_ENCODING_UNSPECIFIED: ColorEncoding
COLOR_ENCODING_JPEG: ColorEncoding
COLOR_ENCODING_PNG: ColorEncoding
COLOR_ENCODING_RAW_RGB8: ColorEncoding
DEPTH_ENCODING_UNSPECIFIED: DepthEncoding
DEPTH_ENCODING_PNG16: DepthEncoding
DEPTH_ENCODING_RAW_UINT16: DepthEncoding
CAMERA_AXES_UNSPECIFIED: CameraAxes
CAMERA_AXES_OPENCV: CameraAxes
CAMERA_AXES_OPENGL: CameraAxes
WORLD_SOURCE_UNSPECIFIED: WorldSource
WORLD_SOURCE_GIVEN: WorldSource
WORLD_SOURCE_ESTIMATED: WorldSource
WORLD_SOURCE_PRIOR: WorldSource

class Array(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: DType
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[_Union[DType, str]] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class CameraIntrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class ColorImage(_message.Message):
    __slots__ = ("encoding", "data", "width", "height")
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    encoding: ColorEncoding
    data: bytes
    width: int
    height: int
    def __init__(self, encoding: _Optional[_Union[ColorEncoding, str]] = ..., data: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class DepthImage(_message.Message):
    __slots__ = ("encoding", "data", "width", "height", "scale")
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    encoding: DepthEncoding
    data: bytes
    width: int
    height: int
    scale: float
    def __init__(self, encoding: _Optional[_Union[DepthEncoding, str]] = ..., data: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., scale: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("matrix", "invalid")
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    INVALID_FIELD_NUMBER: _ClassVar[int]
    matrix: _containers.RepeatedScalarFieldContainer[float]
    invalid: bool
    def __init__(self, matrix: _Optional[_Iterable[float]] = ..., invalid: _Optional[bool] = ...) -> None: ...

class Vector3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class WorldFrame(_message.Message):
    __slots__ = ("up", "up_source", "up_fixed", "floor_height", "floor_source")
    UP_FIELD_NUMBER: _ClassVar[int]
    UP_SOURCE_FIELD_NUMBER: _ClassVar[int]
    UP_FIXED_FIELD_NUMBER: _ClassVar[int]
    FLOOR_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    FLOOR_SOURCE_FIELD_NUMBER: _ClassVar[int]
    up: Vector3
    up_source: WorldSource
    up_fixed: bool
    floor_height: float
    floor_source: WorldSource
    def __init__(self, up: _Optional[_Union[Vector3, _Mapping]] = ..., up_source: _Optional[_Union[WorldSource, str]] = ..., up_fixed: _Optional[bool] = ..., floor_height: _Optional[float] = ..., floor_source: _Optional[_Union[WorldSource, str]] = ...) -> None: ...
