"""A small schema layer: dataclass fields -> wire converters, built once per class from type hints.

Bodies are msgpack maps keyed by field name (SPEC.md §3), so a newer minor version can add fields
(with defaults) that older readers ignore. Each supported annotation gets a converter pair; the
decode converter validates as it converts, so an accepted message is always a valid one.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from typing import Any

import numpy as np

from .errors import FieldError, NonFiniteError, OversizeError
from .limits import Limits
from .types import Image, Pose, array_from_wire, array_to_wire

INT64_MIN, INT64_MAX = -(2**63), 2**64 - 1  # uint64 allowed for sequence numbers and timestamps

Decoder = Callable[[Any, Limits, str], Any]
Encoder = Callable[[Any], Any]

_STRUCTS: dict[type, tuple[Encoder, Decoder]] = {}


def _dec_int(v: Any, lim: Limits, name: str) -> int:
    if type(v) is not int:
        raise FieldError(f"{name}: expected an integer, got {type(v).__name__}")
    return v


def _dec_float(v: Any, lim: Limits, name: str) -> float:
    t = type(v)
    if t is float:
        if not math.isfinite(v):
            raise NonFiniteError(f"{name}: NaN or infinite value")
        return v
    if t is int:
        return float(v)
    raise FieldError(f"{name}: expected a number, got {t.__name__}")


def _dec_bool(v: Any, lim: Limits, name: str) -> bool:
    if type(v) is not bool:
        raise FieldError(f"{name}: expected a boolean, got {type(v).__name__}")
    return v


def _dec_str(v: Any, lim: Limits, name: str) -> str:
    if type(v) is not str:
        raise FieldError(f"{name}: expected a string, got {type(v).__name__}")
    if len(v) > lim.max_string:
        raise OversizeError(f"{name}: string of {len(v)} chars > limit {lim.max_string}")
    return v


def _dec_bytes(v: Any, lim: Limits, name: str) -> bytes:
    if type(v) is not bytes:
        raise FieldError(f"{name}: expected bytes, got {type(v).__name__}")
    if len(v) > lim.max_array_bytes:
        raise OversizeError(f"{name}: {len(v)} bytes > limit {lim.max_array_bytes}")
    return v


def _ident(v: Any) -> Any:
    return v


def _converters(tp: Any) -> tuple[Encoder, Decoder]:
    """Encoder/decoder for one annotation."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"unsupported union {tp}")
        enc, dec = _converters(args[0])

        def dec_opt(v: Any, lim: Limits, name: str) -> Any:
            return None if v is None else dec(v, lim, name)

        def enc_opt(v: Any) -> Any:
            return None if v is None else enc(v)

        return enc_opt, dec_opt
    if tp is int:
        return _ident, _dec_int
    if tp is float:
        return float, _dec_float
    if tp is bool:
        return bool, _dec_bool
    if tp is str:
        return _ident, _dec_str
    if tp is bytes:
        return bytes, _dec_bytes
    if tp is Pose:
        return Pose.to_list, Pose.from_list
    if tp is Image:
        return Image.to_wire, Image.from_wire
    if tp is np.ndarray:
        return array_to_wire, array_from_wire
    if origin is list:
        (item,) = typing.get_args(tp)
        ienc, idec = _converters(item)

        def dec_list(v: Any, lim: Limits, name: str) -> list[Any]:
            if type(v) is not list:
                raise FieldError(f"{name}: expected a list, got {type(v).__name__}")
            if len(v) > lim.max_list:
                raise OversizeError(f"{name}: list of {len(v)} > limit {lim.max_list}")
            return [idec(x, lim, f"{name}[{i}]") for i, x in enumerate(v)]

        def enc_list(v: Any) -> list[Any]:
            return [ienc(x) for x in v]

        return enc_list, dec_list
    if origin is dict:
        kt, vt = typing.get_args(tp)
        if kt is not str:
            raise TypeError("maps must have string keys")
        venc, vdec = _converters(vt)

        def dec_map(v: Any, lim: Limits, name: str) -> dict[str, Any]:
            if type(v) is not dict:
                raise FieldError(f"{name}: expected a map, got {type(v).__name__}")
            if len(v) > lim.max_map:
                raise OversizeError(f"{name}: map of {len(v)} > limit {lim.max_map}")
            return {_dec_str(k, lim, f"{name} key"): vdec(x, lim, f"{name}[{k!r}]") for k, x in v.items()}

        def enc_map(v: Any) -> dict[str, Any]:
            return {k: venc(x) for k, x in v.items()}

        return enc_map, dec_map
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if tp not in _STRUCTS:
            register_struct(tp)
        return _STRUCTS[tp]
    raise TypeError(f"unsupported field type {tp!r}")


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    name: str
    encode: Encoder
    decode: Decoder
    required: bool
    optional: bool  # None allowed (omitted on the wire)
    default: Any
    check: Callable[[Any, str], None] | None = None


def _specs(cls: type) -> list[FieldSpec]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name.startswith("_"):
            continue
        tp = hints[f.name]
        enc, dec = _converters(tp)
        optional = typing.get_origin(tp) in (typing.Union, types.UnionType)
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = (
            f.default if f.default is not dataclasses.MISSING
            else (f.default_factory if f.default_factory is not dataclasses.MISSING else None)
        )
        check = f.metadata.get("check") if f.metadata else None
        out.append(FieldSpec(f.name, enc, dec, not has_default and not optional, optional, default, check))
    return out


def build_codec(cls: type) -> tuple[Callable[[Any], dict[str, Any]], Callable[[Any, Limits, str], Any]]:
    specs = _specs(cls)
    names = frozenset(s.name for s in specs)

    def encode(obj: Any) -> dict[str, Any]:
        d: dict[str, Any] = {}
        for s in specs:
            v = getattr(obj, s.name)
            if v is None:
                continue  # optional fields travel only when present
            d[s.name] = s.encode(v)
        return d

    def decode(v: Any, lim: Limits, name: str) -> Any:
        if type(v) is not dict:
            raise FieldError(f"{name}: expected a map, got {type(v).__name__}")
        if len(v) > lim.max_map:
            raise OversizeError(f"{name}: map of {len(v)} > limit {lim.max_map}")
        kw: dict[str, Any] = {}
        for s in specs:
            if s.name in v:
                x = v[s.name]
                val = None if (x is None and s.optional) else s.decode(x, lim, f"{name}.{s.name}")
                if s.check is not None and val is not None:
                    s.check(val, f"{name}.{s.name}")
                kw[s.name] = val
            elif s.required:
                raise FieldError(f"{name}: missing required field {s.name!r}")
        # Unknown keys (a newer minor version's fields) are ignored on purpose.
        return cls(**kw)

    decode.field_names = names  # type: ignore[attr-defined]  # for docs and the fuzzer
    return encode, decode


def register_struct(cls: type) -> None:
    _STRUCTS[cls] = build_codec(cls)


def rng(lo: float | None = None, hi: float | None = None) -> dict[str, Any]:
    """Field metadata: value must lie in [lo, hi]."""

    def check(v: Any, name: str) -> None:
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise FieldError(f"{name}: {v} outside [{lo}, {hi}]")

    return {"check": check}


def one_of(*allowed: str) -> dict[str, Any]:
    def check(v: Any, name: str) -> None:
        if v not in allowed:
            raise FieldError(f"{name}: {v!r} is not one of {', '.join(allowed)}")

    return {"check": check}
