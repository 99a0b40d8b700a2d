"""One exception type for every bad input, with a machine-readable code per cause.

Receivers catch ``ProtocolError`` alone: the codec wraps every failure of msgpack, numpy or our own
checks in it, so a bad datagram can be counted and dropped without taking a receive loop down.
"""

from __future__ import annotations

from typing import Any


class ProtocolError(ValueError):
    """A message could not be accepted. ``code`` names the cause (see ``CODES``)."""

    code = "invalid"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code

    def __reduce__(self) -> tuple[Any, ...]:  # keep the code across pickling (multiprocessing workers)
        return (self.__class__, (str(self),), {"code": self.code})


class TruncatedError(ProtocolError):
    code = "truncated"


class OversizeError(ProtocolError):
    code = "oversize"


class VersionError(ProtocolError):
    code = "version"


class UnknownTypeError(ProtocolError):
    code = "unknown_type"


class FieldError(ProtocolError):
    code = "field"


class NonFiniteError(FieldError):
    code = "non_finite"


class QuaternionError(FieldError):
    code = "quaternion"


class ImageError(FieldError):
    code = "image"


class AuthError(ProtocolError):
    code = "auth"


class ReplayError(ProtocolError):
    code = "replay"


class FragmentError(ProtocolError):
    code = "fragment"


class TextFormatError(ProtocolError):
    code = "text"


CODES = (
    "invalid", "truncated", "oversize", "version", "unknown_type", "field", "non_finite",
    "quaternion", "image", "auth", "replay", "fragment", "text",
)
