"""Limits on everything that arrives from outside. Defaults are safe for a lab rig; all are configurable."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar


@dataclass(frozen=True)
class Limits:
    max_message_bytes: int = 8 * 1024 * 1024  # a whole (reassembled) message
    max_string: int = 256  # any str anywhere in a message, in UTF-8 bytes
    max_list: int = 1024  # any list field, in items
    max_map: int = 64  # any map field (and the envelope / bodies), in entries
    max_array_bytes: int = 4 * 1024 * 1024  # one numeric array's payload
    max_array_dims: int = 4
    max_image_bytes: int = 4 * 1024 * 1024  # one JPEG
    max_image_side: int = 4096  # width or height, pixels
    max_sender_id: int = 64  # src and clk, in UTF-8 bytes
    quaternion_tolerance: float = 1e-3  # |‖q‖ − 1| above this is refused
    # UDP fragmentation and reassembly
    max_datagram: int = 65000  # payload of one datagram we send or accept
    max_fragments: int = 256  # fragments in one message
    max_partial_messages: int = 64  # messages under reassembly at once
    max_reassembly_bytes: int = 32 * 1024 * 1024  # memory held by partial messages, in all
    reassembly_timeout_s: float = 0.5  # a partial message older than this is dropped

    if TYPE_CHECKING:  # not a field (no annotation at run time, ClassVar for mypy): set in __post_init__
        _str_bytes: ClassVar[int]

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if isinstance(value, int | float) and not value > 0:
                raise ValueError(f"Limits.{name} must be positive, got {value!r}")
        # (kept for callers of the old name: string limits are in UTF-8 bytes, as msgpack counts them)
        object.__setattr__(self, "_str_bytes", self.max_string)


DEFAULT_LIMITS = Limits()
