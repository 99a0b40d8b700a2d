"""Value types carried inside message bodies: poses, JPEG images and numeric arrays.

Wire forms (see SPEC.md §4):
- ``Pose``  -> array of 7 float64 ``[x, y, z, qx, qy, qz, qw]`` (metres, unit quaternion, Hamilton, xyzw)
- ``Image`` -> map ``{"fmt": "jpeg", "w": int, "h": int, "data": bin}``
- ``Array`` -> map ``{"dtype": "<f4", "shape": [int...], "data": bin}`` (little-endian, C order)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import FieldError, ImageError, NonFiniteError, OversizeError, QuaternionError
from .limits import Limits

_isfinite = math.isfinite


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid transform: position in metres and a unit quaternion (x, y, z, w)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @classmethod
    def identity(cls) -> Pose:
        return cls()

    @classmethod
    def from_list(cls, v: Any, limits: Limits, name: str = "pose") -> Pose:
        if type(v) is not list or len(v) != 7:
            raise FieldError(f"{name}: expected a list of 7 numbers [x,y,z,qx,qy,qz,qw]")
        for x in v:
            t = type(x)
            if t is not float and t is not int:
                raise FieldError(f"{name}: expected numbers, got {t.__name__}")
            if not _isfinite(x):
                raise NonFiniteError(f"{name}: NaN or infinite value")
        qx, qy, qz, qw = v[3], v[4], v[5], v[6]
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if abs(n - 1.0) > limits.quaternion_tolerance:
            raise QuaternionError(f"{name}: quaternion norm {n:.6f} is not 1")
        # Renormalise the accepted small error so downstream maths sees an exact unit quaternion.
        return cls((float(v[0]), float(v[1]), float(v[2])), (qx / n, qy / n, qz / n, qw / n))

    def to_list(self) -> list[float]:
        p, q = self.position, self.orientation
        return [float(p[0]), float(p[1]), float(p[2]), float(q[0]), float(q[1]), float(q[2]), float(q[3])]

    def validate(self, limits: Limits, name: str = "pose") -> None:
        Pose.from_list(self.to_list(), limits, name)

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


def jpeg_size(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(width, height) from a JPEG's SOF marker without decoding it. Raises ImageError if absent."""
    b = memoryview(data)
    n = len(b)
    if n < 4 or b[0] != 0xFF or b[1] != 0xD8:
        raise ImageError("image: not a JPEG (no SOI marker)")
    i = 2
    while i + 4 <= n:
        if b[i] != 0xFF:
            raise ImageError("image: corrupt JPEG marker stream")
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seglen = (b[i + 2] << 8) | b[i + 3]
        if seglen < 2:
            raise ImageError("image: corrupt JPEG segment length")
        # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                break
            h = (b[i + 5] << 8) | b[i + 6]
            w = (b[i + 7] << 8) | b[i + 8]
            return w, h
        if marker == 0xDA:  # start of scan before any SOF
            break
        i += 2 + seglen
    raise ImageError("image: JPEG has no frame header (SOF)")


@dataclass(frozen=True, slots=True)
class Image:
    """An encoded image as it travels: JPEG bytes and their pixel size."""

    data: bytes
    width: int
    height: int
    format: str = "jpeg"

    @classmethod
    def from_wire(cls, v: Any, limits: Limits, name: str = "image") -> Image:
        if type(v) is not dict:
            raise FieldError(f"{name}: expected a map")
        try:
            fmt, w, h, data = v["fmt"], v["w"], v["h"], v["data"]
        except KeyError as e:
            raise FieldError(f"{name}: missing key {e.args[0]!r}") from None
        if fmt != "jpeg":
            raise ImageError(f"{name}: unsupported format {fmt!r} (only 'jpeg')")
        if type(w) is not int or type(h) is not int or type(data) is not bytes:
            raise FieldError(f"{name}: w and h must be integers and data bytes")
        img = cls(data, w, h, fmt)
        img.validate(limits, name)
        return img

    def to_wire(self) -> dict[str, Any]:
        return {"fmt": self.format, "w": self.width, "h": self.height, "data": self.data}

    def validate(self, limits: Limits, name: str = "image") -> None:
        if not (0 < self.width <= limits.max_image_side and 0 < self.height <= limits.max_image_side):
            raise ImageError(f"{name}: size {self.width}x{self.height} outside 1..{limits.max_image_side}")
        if len(self.data) > limits.max_image_bytes:
            raise OversizeError(f"{name}: {len(self.data)} bytes > limit {limits.max_image_bytes}")
        w, h = jpeg_size(self.data)
        if (w, h) != (self.width, self.height):
            raise ImageError(f"{name}: declared {self.width}x{self.height} but JPEG is {w}x{h}")


_DTYPES = {"<f4", "<f8", "<i1", "<i2", "<i4", "<i8", "<u1", "<u2", "<u4", "<u8", "|u1", "|i1", "|b1"}


def array_to_wire(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    a = a.astype(dt, copy=False)
    return {"dtype": dt.str, "shape": list(a.shape), "data": a.tobytes()}


def array_from_wire(v: Any, limits: Limits, name: str = "array") -> np.ndarray:
    if type(v) is not dict:
        raise FieldError(f"{name}: expected a map")
    try:
        dtype, shape, data = v["dtype"], v["shape"], v["data"]
    except KeyError as e:
        raise FieldError(f"{name}: missing key {e.args[0]!r}") from None
    if dtype not in _DTYPES:
        raise FieldError(f"{name}: dtype {dtype!r} not allowed")
    if type(shape) is not list or len(shape) > limits.max_array_dims:
        raise FieldError(f"{name}: shape must be a list of at most {limits.max_array_dims} ints")
    if type(data) is not bytes:
        raise FieldError(f"{name}: data must be bytes")
    if len(data) > limits.max_array_bytes:
        raise OversizeError(f"{name}: {len(data)} bytes > limit {limits.max_array_bytes}")
    count = 1
    for s in shape:
        if type(s) is not int or s < 0:
            raise FieldError(f"{name}: shape entries must be non-negative ints")
        count *= s
    dt = np.dtype(dtype)
    if count * dt.itemsize != len(data):
        raise FieldError(f"{name}: {len(data)} bytes do not fill shape {shape} of {dtype}")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if dt.kind == "f" and not np.isfinite(arr).all():
        raise NonFiniteError(f"{name}: NaN or infinite value")
    return arr
