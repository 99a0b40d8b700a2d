"""Value types carried inside message bodies: poses, JPEG images and numeric arrays.

Wire forms (see SPEC.md §7):
- ``Pose``  -> array of 7 float64 ``[x, y, z, qx, qy, qz, qw]`` (metres, unit quaternion, Hamilton, xyzw)
- ``Image`` -> map ``{"fmt": "jpeg", "w": int, "h": int, "data": bin}`` (keys in that order)
- ``Array`` -> map ``{"dtype": "<f4", "shape": [int...], "data": bin}`` (little-endian, C order)

The ``*_from_wire`` functions validate while they convert and are on the hot path of every decode,
so they are written flat (no helper calls on the accepting path); the error branches are the slow ones.
The ``*_to_wire`` functions run the same checks on the sending side, so a sender finds out about a NaN
or a wrong image size at ``encode`` rather than from a receiver's error counter.
"""

from __future__ import annotations

import math
import numbers
import operator
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoguide.protocol.errors import (
    FieldError,
    ImageError,
    NonFiniteError,
    OversizeError,
    ProtocolError,
    QuaternionError,
)
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits

_INF = math.inf
_NINF = -math.inf
_new = object.__new__
_sqrt = math.sqrt
# Squared-norm bounds for the default quaternion tolerance (fast path; other Limits take the slow one).
# Squared norms this close to 1 count as unit already (32 ulps: more than renormalising leaves behind).
UNIT_LO = 1.0 - 32 * 2.220446049250313e-16
UNIT_HI = 1.0 + 32 * 2.220446049250313e-16
_Q_TOL = DEFAULT_LIMITS.quaternion_tolerance
_Q_LO = (1.0 - _Q_TOL) ** 2
_Q_HI = (1.0 + _Q_TOL) ** 2


def to_float(x: Any, name: str) -> float:
    """A finite float from a Python/numpy number; bools and strings are refused (slow path)."""
    if type(x) is bool or isinstance(x, np.bool_) or not isinstance(x, numbers.Real):
        raise FieldError(f"{name}: expected a number, got {type(x).__name__}")
    f = float(x)
    if not (_NINF < f < _INF):
        raise NonFiniteError(f"{name}: NaN or infinite value")
    return f


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid transform: position in metres and a unit quaternion (x, y, z, w)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @classmethod
    def identity(cls) -> Pose:
        return cls()


    def to_list(self) -> list[float]:
        """The wire form, validated (finite, unit quaternion)."""
        return list(pose_to_wire(self))

    def validate(self, limits: Limits = DEFAULT_LIMITS, name: str = "pose") -> None:
        pose_from_wire(pose_to_wire(self, name), limits, name)

    # numpy helpers -----------------------------------------------------------------------------
    def as_matrix(self) -> np.ndarray:
        """4×4 homogeneous transform."""
        x, y, z, w = self.orientation
        m = np.eye(4)
        m[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
        m[:3, 3] = self.position
        return m

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        r = np.asarray(m, dtype=float)[:3, :3]
        t = np.asarray(m, dtype=float)[:3, 3]
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s = math.sqrt(tr + 1.0) * 2
            w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
        elif r[1, 1] > r[2, 2]:
            s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
        else:
            s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
        n = math.sqrt(x * x + y * y + z * z + w * w)
        if w < 0:  # canonical hemisphere, so equal rotations compare equal
            n = -n
        return cls((float(t[0]), float(t[1]), float(t[2])), (x / n, y / n, z / n, w / n))


def _pose_numbers(v: Any, limits: Limits, name: str) -> list[float]:
    """Type-check and convert the 7 numbers one by one (slow path: ints, errors)."""
    if type(v) is not list or len(v) != 7:
        raise FieldError(f"{name}: expected a list of 7 numbers [x,y,z,qx,qy,qz,qw]")
    out = []
    for i, x in enumerate(v):
        t = type(x)
        if t is not float and t is not int:
            raise FieldError(f"{name}[{i}]: expected a number, got {t.__name__}")
        f = float(x)
        if not (_NINF < f < _INF):
            raise NonFiniteError(f"{name}[{i}]: NaN or infinite value")
        out.append(f)
    return out


def _unit(qx: float, qy: float, qz: float, qw: float, limits: Limits, name: str) -> tuple[float, ...]:
    n2 = qx * qx + qy * qy + qz * qz + qw * qw
    if UNIT_LO <= n2 <= UNIT_HI:
        return qx, qy, qz, qw
    tol = limits.quaternion_tolerance
    if not ((1.0 - tol) ** 2 <= n2 <= (1.0 + tol) ** 2):  # also False for an overflowing n2
        raise QuaternionError(f"{name}: quaternion norm {math.sqrt(n2):.6g} is not 1")
    n = math.sqrt(n2)
    return qx / n, qy / n, qz / n, qw / n


def _pose_slow(v: Any, limits: Limits, name: str) -> Pose:
    x, y, z, qx, qy, qz, qw = _pose_numbers(v, limits, name)
    p: Any = _new(_PoseBuilder)
    p.position = (x, y, z)
    p.orientation = _unit(qx, qy, qz, qw, limits, name)
    p.__class__ = Pose
    return p  # type: ignore[no-any-return]  # a _PoseBuilder whose class is now Pose


def pose_from_wire(v: Any, limits: Limits, name: str = "pose") -> Pose:
    """``[x, y, z, qx, qy, qz, qw]`` -> Pose. Refuses non-numbers, NaN/inf and non-unit quaternions.

    A quaternion within ``limits.quaternion_tolerance`` of unit norm is renormalised, so downstream maths
    always sees a unit quaternion; one already unit to double precision (squared norm within 32 ulps of 1)
    is kept bit for bit, so decoding what we encoded gives back the same numbers.
    """
    if type(v) is list and len(v) == 7:
        x, y, z, qx, qy, qz, qw = v
        # A finite sum means every term is finite (NaN and ±inf propagate); a sum that overflows from
        # huge finite values is sorted out exactly by the slow path.
        if (type(x) is float and type(y) is float and type(z) is float and type(qx) is float
                and type(qy) is float and type(qz) is float and type(qw) is float
                and _NINF < x + y + z + qx + qy + qz + qw < _INF):
            n2 = qx * qx + qy * qy + qz * qz + qw * qw
            if UNIT_LO <= n2 <= UNIT_HI:
                p: Any = _new(_PoseBuilder)
                p.position = (x, y, z)
                p.orientation = (qx, qy, qz, qw)
                p.__class__ = Pose
                return p  # type: ignore[no-any-return]  # a _PoseBuilder whose class is now Pose
            if _Q_LO <= n2 <= _Q_HI and limits.quaternion_tolerance == _Q_TOL:  # float32 senders
                n = _sqrt(n2)
                p = _new(_PoseBuilder)
                p.position = (x, y, z)
                p.orientation = (qx / n, qy / n, qz / n, qw / n)
                p.__class__ = Pose
                return p  # type: ignore[no-any-return]  # a _PoseBuilder whose class is now Pose
    return _pose_slow(v, limits, name)


def _pose_to_wire_slow(p: Any, name: str, limits: Limits) -> tuple[float, ...]:
    try:
        v = [*p.position, *p.orientation]
    except (AttributeError, TypeError):
        raise FieldError(f"{name}: expected a Pose, got {type(p).__name__}") from None
    if len(v) != 7:
        raise FieldError(f"{name}: position needs 3 numbers and orientation 4")
    x, y, z, qx, qy, qz, qw = (to_float(e, f"{name}[{i}]") for i, e in enumerate(v))
    _unit(qx, qy, qz, qw, limits, name)
    return x, y, z, qx, qy, qz, qw


def pose_to_wire(p: Any, name: str = "pose", limits: Limits = DEFAULT_LIMITS) -> tuple[float, ...]:
    """Pose -> its wire form (a 7-tuple; msgpack packs it as an array), refusing what a receiver
    would refuse: non-numbers, NaN/inf, a quaternion whose norm is not 1 within tolerance."""
    if type(p) is Pose:
        pos = p.position
        ori = p.orientation
        if type(pos) is tuple and type(ori) is tuple and len(pos) == 3 and len(ori) == 4:
            v = pos + ori
            x, y, z, qx, qy, qz, qw = v
            if (type(x) is float and type(y) is float and type(z) is float and type(qx) is float
                    and type(qy) is float and type(qz) is float and type(qw) is float
                    and _NINF < x + y + z + qx + qy + qz + qw < _INF
                    and _Q_LO <= qx * qx + qy * qy + qz * qz + qw * qw <= _Q_HI):
                return v
    return _pose_to_wire_slow(p, name, limits)


# JPEG ---------------------------------------------------------------------------------------------
# Markers without a length field: TEM (01), RST0..7 (D0..D7), SOI (D8). EOI (D9) before a frame
# header means there is none. SOF0..SOF15 are C0..CF except DHT (C4), JPG (C8) and DAC (CC).
_NO_LENGTH = frozenset([0x01, 0xD0, 0xD1, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8])
_SOF = frozenset([0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF])
_MARKER = struct.Struct(">BBH").unpack_from  # 0xFF, marker, segment length


# Recent (header prefix -> size) results. The walk reads nothing beyond the prefix it caches, so any
# JPEG that starts with the same bytes has the same answer; frames of one camera share their header
# (APP0, quantisation tables, frame header), which makes the common case one ``startswith``.
_JPEG_CACHE: list[tuple[bytes, tuple[int, int]]] = []
_JPEG_CACHE_SIZE = 4
_JPEG_CACHE_MAX_PREFIX = 1024


def jpeg_size(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(width, height) from a JPEG's frame header (SOF) without decoding it. Raises ImageError if absent."""
    global _JPEG_CACHE
    b = data if type(data) is bytes else bytes(data)
    for prefix, size in _JPEG_CACHE:
        if b.startswith(prefix):
            return size
    size, end = _jpeg_walk(b)
    if end <= _JPEG_CACHE_MAX_PREFIX:
        prefix = b[:end]
        _JPEG_CACHE = [(prefix, size)] + [e for e in _JPEG_CACHE if e[0] != prefix][:_JPEG_CACHE_SIZE - 1]
    return size


def _jpeg_walk(b: bytes) -> tuple[tuple[int, int], int]:
    """Walk the marker segments from SOI to the frame header (a handful of hops for a camera JPEG:
    APPn, DQT, SOF). Every step moves forward and nothing is read past the data. Returns the size and
    how many leading bytes the answer depends on."""
    n = len(b)
    if n < 4 or b[0] != 0xFF or b[1] != 0xD8:
        raise ImageError("image: not a JPEG (no SOI marker)")
    i = 2
    while i + 4 <= n:
        ff, m, seglen = _MARKER(b, i)
        if ff != 0xFF:
            raise ImageError("image: corrupt JPEG marker stream")
        if m in _SOF:
            if seglen < 8 or i + 9 > n:
                break
            return ((b[i + 7] << 8) | b[i + 8], (b[i + 5] << 8) | b[i + 6]), i + 9
        if m == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if m in _NO_LENGTH:
            i += 2
            continue
        if m == 0xDA or m == 0xD9 or m == 0x00:  # scan data or end of image before any frame header
            break
        if seglen < 2:
            raise ImageError("image: corrupt JPEG segment length")
        i += 2 + seglen
    raise ImageError("image: JPEG has no frame header (SOF)")


@dataclass(frozen=True, slots=True)
class Image:
    """An encoded image as it travels: JPEG bytes and their pixel size."""

    data: bytes
    width: int
    height: int
    format: str = "jpeg"


    def to_wire(self) -> dict[str, Any]:
        return image_to_wire(self)

    def validate(self, limits: Limits = DEFAULT_LIMITS, name: str = "image") -> None:
        image_from_wire(image_to_wire(self, name), limits, name)


_IMAGE_KEYS = operator.itemgetter("fmt", "w", "h", "data")


class _ImageBuilder:
    """Same slots as Image without the frozen ``__setattr__``: decoding fills one of these with plain
    (fast) attribute stores and then sets its ``__class__`` to Image, cheaper than the frozen
    ``__init__`` or the slot descriptors."""

    __slots__ = ("data", "width", "height", "format")


class _PoseBuilder:
    """Same slots as Pose (see _ImageBuilder)."""

    __slots__ = ("position", "orientation")


def _image_error(v: Any, limits: Limits, name: str) -> ProtocolError:
    """Why ``image_from_wire`` refused ``v`` (the slow path, for bad input only)."""
    if type(v) is not dict:
        return FieldError(f"{name}: expected a map, got {type(v).__name__}")
    for k in ("fmt", "w", "h", "data"):
        if k not in v:
            return FieldError(f"{name}: missing key {k!r}")
    fmt, w, h, data = v["fmt"], v["w"], v["h"], v["data"]
    if type(fmt) is not str:
        return FieldError(f"{name}: fmt must be a string")
    if fmt != "jpeg":
        return ImageError(f"{name}: unsupported format {fmt[:32]!r} (only 'jpeg')")
    try:
        _check_image(data, w, h, limits, name)
    except ProtocolError as e:
        return e
    return FieldError(f"{name}: invalid image")


def _check_image(data: Any, w: Any, h: Any, limits: Limits, name: str) -> None:
    if type(w) is not int or type(h) is not int or type(data) is not bytes:
        raise FieldError(f"{name}: w and h must be integers and data bytes")
    side = limits.max_image_side
    if not (0 < w <= side and 0 < h <= side):
        raise ImageError(f"{name}: size {w}x{h} outside 1..{side}")
    if len(data) > limits.max_image_bytes:
        raise OversizeError(f"{name}: {len(data)} bytes > limit {limits.max_image_bytes}")
    jw, jh = jpeg_size(data)
    if jw != w or jh != h:
        raise ImageError(f"{name}: declared {w}x{h} but the JPEG is {jw}x{jh}")


def image_from_wire(v: Any, limits: Limits, name: str = "image") -> Image:
    """``{"fmt": "jpeg", "w", "h", "data"}`` -> Image, checking the size against the JPEG's frame header."""
    if type(v) is dict:
        try:
            fmt, w, h, data = _IMAGE_KEYS(v)
        except KeyError:
            fmt = None
        if fmt == "jpeg" and type(w) is int and type(h) is int and type(data) is bytes:
            side = limits.max_image_side
            if 0 < w <= side and 0 < h <= side and len(data) <= limits.max_image_bytes \
                    and jpeg_size(data) == (w, h):
                img: Any = _new(_ImageBuilder)
                img.data = data
                img.width = w
                img.height = h
                img.format = "jpeg"
                img.__class__ = Image
                return img  # type: ignore[no-any-return]  # an _ImageBuilder whose class is now Image
    raise _image_error(v, limits, name)


def image_to_wire(img: Any, name: str = "image", limits: Limits = DEFAULT_LIMITS) -> dict[str, Any]:
    """Image -> its wire map, refusing a size that does not match the JPEG's frame header."""
    if type(img) is Image:
        data, w, h = img.data, img.width, img.height
        if (img.format == "jpeg" and type(data) is bytes and type(w) is int and type(h) is int
                and 0 < w <= limits.max_image_side and 0 < h <= limits.max_image_side
                and jpeg_size(data) == (w, h)):
            return {"fmt": "jpeg", "w": w, "h": h, "data": data}
    return _image_to_wire_slow(img, name, limits)


def _image_to_wire_slow(img: Any, name: str, limits: Limits) -> dict[str, Any]:
    try:
        fmt, w, h, data = img.format, img.width, img.height, img.data
    except AttributeError:
        raise FieldError(f"{name}: expected an Image, got {type(img).__name__}") from None
    if fmt != "jpeg":
        raise ImageError(f"{name}: unsupported format {fmt!r} (only 'jpeg')")
    if type(data) is not bytes and isinstance(data, bytearray | memoryview):
        data = bytes(data)
    if type(w) is not int and isinstance(w, np.integer):
        w = int(w)
    if type(h) is not int and isinstance(h, np.integer):
        h = int(h)
    _check_image(data, w, h, limits, name)
    return {"fmt": "jpeg", "w": w, "h": h, "data": data}


# Arrays -------------------------------------------------------------------------------------------
_DTYPES = frozenset(["<f4", "<f8", "<i1", "<i2", "<i4", "<i8", "<u1", "<u2", "<u4", "<u8", "|u1", "|i1", "|b1"])


def array_to_wire(a: Any, name: str = "array") -> dict[str, Any]:
    if not isinstance(a, np.ndarray):
        raise FieldError(f"{name}: expected a numpy array, got {type(a).__name__}")
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    if dt.str not in _DTYPES:
        raise FieldError(f"{name}: dtype {dt.str!r} not allowed (one of {', '.join(sorted(_DTYPES))})")
    a = np.ascontiguousarray(a, dtype=dt)
    if dt.kind == "f" and not np.isfinite(a).all():
        raise NonFiniteError(f"{name}: NaN or infinite value")
    return {"dtype": dt.str, "shape": list(a.shape), "data": a.tobytes()}


def array_from_wire(v: Any, limits: Limits, name: str = "array") -> np.ndarray:
    """A read-only numpy array viewing the received bytes (no copy)."""
    if type(v) is not dict:
        raise FieldError(f"{name}: expected a map, got {type(v).__name__}")
    try:
        dtype, shape, data = v["dtype"], v["shape"], v["data"]
    except KeyError as e:
        raise FieldError(f"{name}: missing key {e.args[0]!r}") from None
    if type(dtype) is not str or dtype not in _DTYPES:
        raise FieldError(f"{name}: dtype {str(dtype)[:16]!r} not allowed")
    if type(shape) is not list or len(shape) > limits.max_array_dims:
        raise FieldError(f"{name}: shape must be a list of at most {limits.max_array_dims} ints")
    if type(data) is not bytes:
        raise FieldError(f"{name}: data must be bytes")
    if len(data) > limits.max_array_bytes:
        raise OversizeError(f"{name}: {len(data)} bytes > limit {limits.max_array_bytes}")
    count = 1
    for s in shape:
        if type(s) is not int or not (0 <= s < 2**31):
            raise FieldError(f"{name}: shape entries must be ints in 0..2^31-1")
        count *= s
    dt = np.dtype(dtype)
    if count * dt.itemsize != len(data):
        raise FieldError(f"{name}: {len(data)} bytes do not fill shape {shape} of {dtype}")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if dt.kind == "f" and not np.isfinite(arr).all():
        raise NonFiniteError(f"{name}: NaN or infinite value")
    if dt.kind == "b" and arr.view(np.uint8).max(initial=0) > 1:
        raise FieldError(f"{name}: boolean array holds bytes other than 0 and 1")
    return arr
