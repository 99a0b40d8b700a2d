"""The schema layer: each message dataclass gets a generated body encoder and decoder.

Bodies are msgpack maps keyed by field name (SPEC.md §5; versioning §4), so a newer minor version can
add fields (with defaults) that older readers ignore. At registration time we read the class's type
hints and write flat Python functions with ``exec``: every field's type, limit and range check inlined,
all values fetched with one ``itemgetter`` call, the common Pose and Image cases inline, and the frozen
dataclass built as a plain object whose ``__class__`` is then set (a third of the cost of its
``__init__``). That keeps encode+decode within a small factor of bare msgpack while every field is
still validated (benchmarks/protocol.py measures the factor).

Why generated and not a table read by a loop (issue 13): a table-driven codec with the same checks,
byte-identical output and identical errors was measured against this one side by side in
benchmarks/protocol.py (EdgeFrame with two 40 KB JPEGs, encode+decode): 2.6-3.3x bare msgpack against
2.2-3.1x here, its body decoder and lean encoder about twice as slow (9 us vs 4.5 us, 4.4 us vs 2.3 us
on a shared 2-core box). It missed the 1.5x bound, so the faster one stays.

The decoder validates as it converts, so an accepted message is always a valid one. There are two
encoders: the checking one runs every check a receiver runs except the size limits (``encode(...,
validate=True)``); the lean one, the default, checks only what is cheap (NaN/inf, poses, enumerations,
ranges) and leaves types to msgpack, falling back to the checking encoder when msgpack refuses a value
(a numpy scalar is converted there). Both write the same bytes for a valid message.

Supported field types: ``int`` (int64), ``float`` (float64, finite), ``bool``, ``str``, ``bytes``,
``Pose``, ``Image``, ``np.ndarray``, ``list[T]``, ``dict[str, T]``, another registered dataclass, and
``T | None`` of any of these (nil on the wire when None).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import operator
import os
import types
import typing
from collections.abc import Callable
from typing import Any

import numpy as np

from egoguide.protocol import types as _types
from egoguide.protocol.errors import FieldError, ImageError, NonFiniteError, OversizeError
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits
from egoguide.protocol.types import (
    Image,
    Pose,
    array_from_wire,
    array_to_wire,
    image_from_wire,
    image_to_wire,
    pose_from_wire,
    pose_to_wire,
    to_float,
)

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1

BodyEncoder = Callable[..., dict[str, Any]]
BodyDecoder = Callable[[Any, Limits, str], Any]

_STRUCTS: dict[type, tuple[BodyEncoder, BodyEncoder, BodyDecoder, BodyEncoder]] = {}
_MISSING = object()


# Error paths (never on the accepting path, so they may be slow and chatty) --------------------------
def _short(x: Any) -> str:
    r = repr(x)
    return r if len(r) <= 40 else r[:37] + "..."


def _bad_type(x: Any, name: str, want: str) -> typing.NoReturn:
    raise FieldError(f"{name}: expected {want}, got {type(x).__name__}")


def _bad_int(x: Any, name: str) -> typing.NoReturn:
    if type(x) is not int:
        _bad_type(x, name, "an integer")
    raise FieldError(f"{name}: integer {x} outside the int64 range")


def _nonfinite(name: str) -> typing.NoReturn:
    raise NonFiniteError(f"{name}: NaN or infinite value")


def _dec_float_slow(x: Any, name: str) -> float:
    if type(x) is int:  # an integer where a float is expected is accepted (some encoders shorten 0.0)
        return float(x)
    if type(x) is float:
        _nonfinite(name)
    _bad_type(x, name, "a number")


def _enc_int_slow(x: Any, name: str) -> int:
    if type(x) is bool or isinstance(x, np.bool_):
        _bad_type(x, name, "an integer")
    try:
        v = operator.index(x)  # int subclasses (IntFlag) and numpy integers
    except TypeError:
        _bad_type(x, name, "an integer")
    if not (INT64_MIN <= v <= INT64_MAX):
        _bad_int(v, name)
    return v


def _enc_bool_slow(x: Any, name: str) -> bool:
    if isinstance(x, np.bool_):
        return bool(x)
    _bad_type(x, name, "a boolean")


def _enc_bytes_slow(x: Any, name: str) -> bytes:
    if isinstance(x, bytearray | memoryview):
        return bytes(x)
    _bad_type(x, name, "bytes")


def _enc_str_slow(x: Any, name: str) -> str:
    if isinstance(x, str):  # a str subclass (StrEnum) travels as its plain value
        return str.__str__(x)
    _bad_type(x, name, "a string")


def _enc_seq_slow(x: Any, name: str) -> list[Any]:
    if isinstance(x, np.ndarray) and x.ndim == 1:
        items: list[Any] = x.tolist()
        return items
    _bad_type(x, name, "a list")


def _long(what: str, n: int, limit: int, name: str) -> typing.NoReturn:
    raise OversizeError(f"{name}: {what} of {n} > limit {limit}")


def _missing(name: str, field: str) -> typing.NoReturn:
    raise FieldError(f"{name}: missing required field {field!r}")


def _out_of_range(x: Any, name: str, lo: Any, hi: Any) -> typing.NoReturn:
    raise FieldError(f"{name}: {x} outside [{lo}, {hi}]")


def _not_one_of(x: Any, name: str, allowed: tuple[str, ...]) -> typing.NoReturn:
    raise FieldError(f"{name}: {_short(x)} is not one of {', '.join(allowed)}")


def _post_init_failed(e: Exception, name: str) -> typing.NoReturn:
    raise FieldError(f"{name}: {e}") from None


# Field metadata ---------------------------------------------------------------------------------
def rng(lo: float | None = None, hi: float | None = None) -> dict[str, Any]:
    """Field metadata: the value must lie in [lo, hi] (either bound may be None)."""
    return {"range": (lo, hi)}


def one_of(*allowed: str) -> dict[str, Any]:
    """Field metadata: the (string) value must be one of ``allowed``."""
    return {"one_of": tuple(allowed)}


# Introspection (docs, SPEC tables, the JSON form, the fuzzer) -------------------------------------
@dataclasses.dataclass(frozen=True)
class FieldInfo:
    name: str
    type: Any  # the resolved annotation
    optional: bool  # ``T | None``: omitted on the wire when None
    required: bool  # no default: must be present on the wire
    default: Any  # the default value, a factory's product, or None
    range: tuple[Any, Any] | None = None
    choices: tuple[str, ...] | None = None
    wire: bool = True  # False for fields not carried on the wire (leading underscore, init=False)


def fields_of(cls: type) -> list[FieldInfo]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        optional = typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)
        if f.default is not dataclasses.MISSING:
            has_default, default = True, f.default
        elif f.default_factory is not dataclasses.MISSING:
            has_default, default = True, f.default_factory()
        else:
            has_default, default = False, None
        md: Any = f.metadata or {}
        out.append(FieldInfo(
            f.name, tp, optional, not has_default and not optional, default, md.get("range"), md.get("one_of"),
            wire=not f.name.startswith("_") and f.init,
        ))
    return out


def wire_type_name(tp: Any) -> str:
    """How SPEC.md names a field's wire type."""
    inner = _unwrap_optional(tp)
    opt = " \\| nil" if inner is not tp else ""
    names = {int: "int64", float: "float64", bool: "bool", str: "str", bytes: "bin", Pose: "Pose", Image: "Image",
             np.ndarray: "Array"}
    if inner in names:
        return names[inner] + opt
    origin = typing.get_origin(inner)
    if origin is list:
        return f"array of {wire_type_name(typing.get_args(inner)[0])}" + opt
    if origin is dict:
        return f"map str → {wire_type_name(typing.get_args(inner)[1])}" + opt
    return getattr(inner, "__name__", str(inner)) + opt


def default_text(info: FieldInfo) -> str:
    """A field's default as SPEC.md writes it: "required", "nil", or the value in JSON."""
    import json

    if info.required:
        return "required"
    if info.default is None:
        return "nil"
    if isinstance(info.default, enum.Enum):
        return str(info.default.value)
    return json.dumps(info.default)


def _unwrap_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"unsupported union {tp}: only T | None")
        return args[0]
    return tp


# Code generation --------------------------------------------------------------------------------
class _Gen:
    """Collects the helper objects a generated function refers to, under unique global names.

    ``blob=True`` generates the encoder the codec uses: large byte strings (image data) are handed out
    through the ``blobs`` list and a placeholder so the codec can splice them into the output with one
    copy (msgpack's packer would copy them twice). ``blob=False`` generates the plain body encoder.
    """

    def __init__(self, blob: bool = False) -> None:
        self.blob = blob
        self.ns: dict[str, Any] = {
            "_bad_type": _bad_type, "_bad_int": _bad_int, "_nonfinite": _nonfinite, "_long": _long,
            "_missing": _missing, "_out_of_range": _out_of_range, "_not_one_of": _not_one_of,
            "_dec_float_slow": _dec_float_slow, "_enc_int_slow": _enc_int_slow, "_to_float": to_float,
            "_enc_bool_slow": _enc_bool_slow, "_enc_bytes_slow": _enc_bytes_slow,
            "_enc_str_slow": _enc_str_slow, "_enc_seq_slow": _enc_seq_slow, "_post_init_failed": _post_init_failed,
            "_pose_dec": pose_from_wire, "_pose_enc": pose_to_wire, "_image_dec": image_from_wire,
            "_image_enc": image_to_wire, "_image_enc_blob": image_to_wire_blob, "_array_dec": array_from_wire,
            "_array_enc": array_to_wire, "_MISSING": _MISSING, "_INF": math.inf, "_NINF": -math.inf,
            "_new": object.__new__, "_setattr": object.__setattr__, "_PLACEHOLDER": BLOB_PLACEHOLDER,
            "_BLOB_MIN": BLOB_MIN, "_Pose": Pose, "_Image": Image, "_ImageBuilder": _types._ImageBuilder,
            "_PoseBuilder": _types._PoseBuilder, "_SIDE": DEFAULT_LIMITS.max_image_side,
            "_Q_LO": _types._Q_LO, "_Q_HI": _types._Q_HI, "_UNIT_LO": _types.UNIT_LO, "_UNIT_HI": _types.UNIT_HI, "_IMAGE_KEYS": _types._IMAGE_KEYS,
            "_jpeg_size": _types.jpeg_size, "_types": _types, "ImageError": ImageError, "_bad_str": _bad_str, "_bad_bytes": _bad_bytes, "_bad_map": _bad_map,
            "_strip_nil": _strip_nil, "_FieldError": FieldError,
        }
        self.n = 0

    def const(self, obj: Any, hint: str = "c") -> str:
        self.n += 1
        name = f"_{hint}{self.n}"
        self.ns[name] = obj
        return name

    def define(self, src: str, fname: str) -> Callable[..., Any]:
        code = compile(src, f"<egoguide.protocol.schema {fname}>", "exec")
        exec(code, self.ns)
        fn = self.ns[fname]
        fn.__source__ = src  # for debugging: print(cls._from_body.__source__)
        return fn  # type: ignore[no-any-return]  # whatever exec defined: a function by construction

    # decode: lines that validate and convert the wire value in variable ``x`` (path expr ``p``,
    # evaluated only on an error branch)
    def dec(self, tp: Any, p: str, ind: str, x: str = "x") -> list[str]:
        if tp is int:
            # msgpack yields integers in [-2^63, 2^64): only the top end can leave int64.
            return [f"{ind}if type({x}) is not int or {x} > 9223372036854775807:",
                    f"{ind}    _bad_int({x}, {p})"]
        if tp is float:
            return [f"{ind}if type({x}) is not float or not (_NINF < {x} < _INF):",
                    f"{ind}    {x} = _dec_float_slow({x}, {p})"]
        if tp is bool:
            return [f"{ind}if type({x}) is not bool:", f"{ind}    _bad_type({x}, {p}, 'a boolean')"]
        if tp is str:
            return [f"{ind}if type({x}) is not str or len({x}) > lim.max_string:",
                    f"{ind}    _bad_str({x}, lim, {p})"]
        if tp is bytes:
            return [f"{ind}if type({x}) is not bytes or len({x}) > lim.max_array_bytes:",
                    f"{ind}    _bad_bytes({x}, lim, {p})"]
        if tp is Pose:
            # The common case inline (seven floats, finite, unit to double precision); anything else,
            # including renormalisation and every error, goes through pose_from_wire.
            return [
                f"{ind}if type({x}) is list and len({x}) == 7:",
                f"{ind}    _a, _b, _c, _d, _e, _f, _g = {x}",
                f"{ind}    if (type(_a) is float and type(_b) is float and type(_c) is float and type(_d) is float",
                f"{ind}            and type(_e) is float and type(_f) is float and type(_g) is float",
                f"{ind}            and _NINF < _a + _b + _c + _d + _e + _f + _g < _INF",
                f"{ind}            and _UNIT_LO <= _d * _d + _e * _e + _f * _f + _g * _g <= _UNIT_HI):",
                f"{ind}        {x} = _new(_PoseBuilder)",
                f"{ind}        {x}.position = (_a, _b, _c)",
                f"{ind}        {x}.orientation = (_d, _e, _f, _g)",
                f"{ind}        {x}.__class__ = _Pose",
                f"{ind}    else:",
                f"{ind}        {x} = _pose_dec({x}, lim, {p})",
                f"{ind}else:",
                f"{ind}    {x} = _pose_dec({x}, lim, {p})",
            ]
        if tp is Image:
            # Inline like Pose; image_from_wire explains any refusal.
            return [
                f"{ind}_a = None",
                f"{ind}if type({x}) is dict:",
                f"{ind}    try:",
                f"{ind}        _a = {x}['fmt']",
                f"{ind}        _b = {x}['w']",
                f"{ind}        _c = {x}['h']",
                f"{ind}        _d = {x}['data']",
                f"{ind}    except KeyError:",
                f"{ind}        _a = None  # (assigned before the missing key: reset it)",
                f"{ind}_e = None",
                f"{ind}if _a == 'jpeg' and type(_d) is bytes:",
                f"{ind}    for _f, _g in _types._JPEG_CACHE:  # jpeg_size's cache, without the call",
                f"{ind}        if _d.startswith(_f):",
                f"{ind}            _e = _g",
                f"{ind}            break",
                f"{ind}    else:",
                f"{ind}        try:",
                f"{ind}            _e = _jpeg_size(_d)",
                f"{ind}        except ImageError:",
                f"{ind}            pass",
                f"{ind}_s = lim.max_image_side",
                f"{ind}if (_e is not None and _e[0] == _b and _e[1] == _c and type(_b) is int and type(_c) is int",
                f"{ind}        and 0 < _b <= _s and 0 < _c <= _s and len(_d) <= lim.max_image_bytes):",
                f"{ind}    {x} = _new(_ImageBuilder)",
                f"{ind}    {x}.data = _d",
                f"{ind}    {x}.width = _b",
                f"{ind}    {x}.height = _c",
                f"{ind}    {x}.format = 'jpeg'",
                f"{ind}    {x}.__class__ = _Image",
                f"{ind}else:",
                f"{ind}    {x} = _image_dec({x}, lim, {p})",
            ]
        if tp is np.ndarray:
            return [f"{ind}{x} = _array_dec({x}, lim, {p})"]
        origin = typing.get_origin(tp)
        if origin is list:
            (item,) = typing.get_args(tp)
            fn = self.const(self.list_decoder(item), "declist")
            return [f"{ind}{x} = {fn}({x}, lim, {p})"]
        if origin is dict:
            kt, vt = typing.get_args(tp)
            if kt is not str:
                raise TypeError("maps must have string keys")
            fn = self.const(self.map_decoder(vt), "decmap")
            return [f"{ind}{x} = {fn}({x}, lim, {p})"]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            fn = self.const(_codecs(tp)[2], "decstruct")
            return [f"{ind}{x} = {fn}({x}, lim, {p})"]
        raise TypeError(f"unsupported field type {tp!r}")

    def checks(self, info: FieldInfo, p: str, ind: str, x: str = "x") -> list[str]:
        out = []
        if info.range is not None:
            lo, hi = info.range
            cond = " and ".join(c for c in (
                f"{lo!r} <= {x}" if lo is not None else "", f"{x} <= {hi!r}" if hi is not None else "") if c)
            out += [f"{ind}if not ({cond}):", f"{ind}    _out_of_range({x}, {p}, {lo!r}, {hi!r})"]
        elif info.choices is not None:
            allowed = self.const(frozenset(info.choices), "choices")
            names = self.const(info.choices, "names")
            out += [f"{ind}if {x} not in {allowed}:", f"{ind}    _not_one_of({x}, {p}, {names})"]
        return out

    # encode: lines that validate and convert the attribute value in ``x``
    def enc(self, tp: Any, p: str, ind: str) -> list[str]:
        b = ", blobs" if self.blob else ""
        if tp is int:
            # Below -2^63 msgpack itself refuses (OverflowError, which the codec turns into FieldError).
            return [f"{ind}if type(x) is not int or x > 9223372036854775807:",
                    f"{ind}    x = _enc_int_slow(x, {p})"]
        if tp is float:
            return [f"{ind}if type(x) is not float or not (_NINF < x < _INF):",
                    f"{ind}    x = _to_float(x, {p})"]
        if tp is bool:
            return [f"{ind}if type(x) is not bool:", f"{ind}    x = _enc_bool_slow(x, {p})"]
        if tp is str:
            return [f"{ind}if type(x) is not str:", f"{ind}    x = _enc_str_slow(x, {p})"]
        if tp is bytes:
            out = [f"{ind}if type(x) is not bytes:", f"{ind}    x = _enc_bytes_slow(x, {p})"]
            if self.blob:
                out += [f"{ind}if len(x) >= _BLOB_MIN:", f"{ind}    blobs.append(x)", f"{ind}    x = _PLACEHOLDER"]
            return out
        if tp is Pose:
            # Inline fast path (a Pose of float tuples, finite, unit within the default tolerance); the
            # rest, and every error, through pose_to_wire. The wire form is the 7-tuple.
            return [
                f"{ind}_v = None",
                f"{ind}if type(x) is _Pose:",
                f"{ind}    _a = x.position",
                f"{ind}    _b = x.orientation",
                f"{ind}    if type(_a) is tuple and type(_b) is tuple and len(_a) == 3 and len(_b) == 4:",
                f"{ind}        _v = _a + _b",
                f"{ind}        _a, _b, _c, _d, _e, _f, _g = _v",
                f"{ind}        if not (type(_a) is float and type(_b) is float and type(_c) is float",
                f"{ind}                and type(_d) is float and type(_e) is float and type(_f) is float",
                f"{ind}                and type(_g) is float and _NINF < _a + _b + _c + _d + _e + _f + _g < _INF",
                f"{ind}                and _Q_LO <= _d * _d + _e * _e + _f * _f + _g * _g <= _Q_HI):",
                f"{ind}            _v = None",
                f"{ind}x = _pose_enc(x, {p}) if _v is None else _v",
            ]
        if tp is Image:
            blob = [f"{ind}        if len(_d) >= _BLOB_MIN:", f"{ind}            blobs.append(_d)",
                    f"{ind}            _d = _PLACEHOLDER"] if self.blob else []
            slow = f"_image_enc_blob(x, blobs, {p})" if self.blob else f"_image_enc(x, {p})"
            return [
                f"{ind}if type(x) is _Image:",
                f"{ind}    _d = x.data",
                f"{ind}    _b = x.width",
                f"{ind}    _c = x.height",
                f"{ind}    if (x.format == 'jpeg' and type(_d) is bytes and type(_b) is int and type(_c) is int",
                f"{ind}            and 0 < _b <= _SIDE and 0 < _c <= _SIDE and _jpeg_size(_d) == (_b, _c)):",
                *blob,
                f"{ind}        x = {{'fmt': 'jpeg', 'w': _b, 'h': _c, 'data': _d}}",
                f"{ind}    else:",
                f"{ind}        x = {slow}",
                f"{ind}else:",
                f"{ind}    x = {slow}",
            ]
        if tp is np.ndarray:
            return [f"{ind}x = _array_enc(x, {p})"]
        origin = typing.get_origin(tp)
        if origin is list:
            (item,) = typing.get_args(tp)
            fn = self.const(self.list_encoder(item), "enclist")
            return [f"{ind}x = {fn}(x{b}, {p})"]
        if origin is dict:
            _, vt = typing.get_args(tp)
            fn = self.const(self.map_encoder(vt), "encmap")
            return [f"{ind}x = {fn}(x{b}, {p})"]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            fn = self.const(_codecs(tp)[1 if self.blob else 0], "encstruct")
            return [f"{ind}x = {fn}(x{b}, {p})"]
        raise TypeError(f"unsupported field type {tp!r}")

    def list_decoder(self, item: Any) -> Callable[..., Any]:
        fname = f"_declist_body{self.n + 1}"
        lines = [f"def {fname}(v, lim, name):",
                 "    if type(v) is not list:", "        _bad_type(v, name, 'a list')",
                 "    if len(v) > lim.max_list:", "        _long('list', len(v), lim.max_list, name)",
                 "    out = []", "    ap = out.append", "    i = 0", "    for x in v:"]
        lines += self.dec(item, 'f"{name}[{i}]"', "        ")
        lines += ["        ap(x)", "        i += 1", "    return out"]
        return self.define("\n".join(lines) + "\n", fname)

    def map_decoder(self, vt: Any) -> Callable[..., Any]:
        fname = f"_decmap_body{self.n + 1}"
        lines = [f"def {fname}(v, lim, name):",
                 "    if type(v) is not dict:", "        _bad_type(v, name, 'a map')",
                 "    if len(v) > lim.max_map:", "        _long('map', len(v), lim.max_map, name)",
                 "    out = {}", "    for k, x in v.items():",
                 "        if type(k) is not str or len(k) > lim.max_string:",
                 "            _bad_str(k, lim, name + ' key')"]
        lines += self.dec(vt, 'f"{name}[{k!r}]"', "        ")
        lines += ["        out[k] = x", "    return out"]
        return self.define("\n".join(lines) + "\n", fname)

    def list_encoder(self, item: Any) -> Callable[..., Any]:
        fname = f"_enclist_body{self.n + 1}"
        b = ", blobs" if self.blob else ""
        lines = [f"def {fname}(v{b}, name):",
                 "    if type(v) is not list and type(v) is not tuple:", "        v = _enc_seq_slow(v, name)",
                 "    out = []", "    ap = out.append", "    i = 0", "    for x in v:"]
        lines += self.enc(item, 'f"{name}[{i}]"', "        ")
        lines += ["        ap(x)", "        i += 1", "    return out"]
        return self.define("\n".join(lines) + "\n", fname)

    def map_encoder(self, vt: Any) -> Callable[..., Any]:
        fname = f"_encmap_body{self.n + 1}"
        b = ", blobs" if self.blob else ""
        lines = [f"def {fname}(v{b}, name):",
                 "    if not isinstance(v, dict):", "        _bad_type(v, name, 'a map')",
                 "    out = {}", "    for k, x in v.items():",
                 "        if type(k) is not str:", "            k = _enc_str_slow(k, name + ' key')"]
        lines += self.enc(vt, 'f"{name}[{k!r}]"', "        ")
        lines += ["        out[k] = x", "    return out"]
        return self.define("\n".join(lines) + "\n", fname)

    def decoder(self, cls: type) -> BodyDecoder:
        """The body decoder of ``cls``.

        Fast path: our encoders send every field (None as nil), so one ``itemgetter`` call fetches all
        values; a KeyError (a field absent: an older minor version, or a sender that omits nil/default
        fields) falls back to a per-field lookup that fills in defaults and reports missing required
        fields. Keys the class does not know (a newer minor version's fields) are never looked at.
        """
        infos = fields_of(cls)
        dc_fields = {f.name: f for f in dataclasses.fields(cls)}
        slotted = "__slots__" in cls.__dict__
        c = self.const(cls, "cls")
        label = getattr(cls, "TYPE", cls.__name__)
        wire = [(k, info) for k, info in enumerate(infos) if info.wire]
        wvars = ", ".join(f"f{k}" for k, _ in wire)

        def default_src(f: Any) -> str:
            if f.default_factory is not dataclasses.MISSING:
                return f"{self.const(f.default_factory, 'factory')}()"
            return self.const(f.default if f.default is not dataclasses.MISSING else None, "default")

        # slow getter: absent fields -> default / None / "missing" error
        sl = ["def _get_slow(v, name):", "    g = v.get"]
        for k, info in wire:
            key = repr(info.name)
            if info.required:
                sl += [f"    f{k} = g({key}, _MISSING)", f"    if f{k} is _MISSING:", f"        _missing(name, {key})"]
            else:
                sl += [f"    f{k} = g({key}, _MISSING)", f"    if f{k} is _MISSING:",
                       f"        f{k} = {default_src(dc_fields[info.name])}"]
        sl.append(f"    return ({wvars}{',' if len(wire) == 1 else ''})")
        get_slow = self.const(self.define("\n".join(sl) + "\n", "_get_slow"), "getslow")

        dl = [f"def _dec(v, lim, name={label!r}):",
              "    if type(v) is not dict or len(v) > lim.max_map:", "        _bad_map(v, lim, name)"]
        if len(wire) == 1:
            (k0, i0), = wire
            dl += ["    try:", f"        f{k0} = v[{i0.name!r}]", "    except KeyError:",
                   f"        (f{k0},) = {get_slow}(v, name)"]
        elif wire:
            # Plain subscripts rather than one itemgetter: as fast, and no tuple for the garbage
            # collector to count (fewer gen-0 collections per message).
            dl.append("    try:")
            dl += [f"        f{k} = v[{info.name!r}]" for k, info in wire]
            dl += ["    except KeyError:", f"        {wvars} = {get_slow}(v, name)"]
        # nil for a field that has a default means the default (SPEC.md §4): not tested on the accepting
        # path; a nil there fails its type check, and the handler retries with such nils removed.
        defaulted = frozenset(i.name for i in infos if i.wire and not i.required and not i.optional)
        fl: list[str] = []
        for k, info in enumerate(infos):
            f = dc_fields[info.name]
            if not info.wire:
                fl.append(f"    f{k} = {default_src(f)}")
                continue
            p = f"name + {'.' + info.name!r}"
            tp = _unwrap_optional(info.type)
            var = f"f{k}"
            body = self.dec(tp, p, "        ", var) + self.checks(info, p, "        ", var)
            fl.append(f"    if {var} is not None:" if info.optional else "    if True:")
            fl += body
        if defaulted:
            dl.append("    try:")
            dl += ["    " + line for line in fl]
            dl += ["    except _FieldError:", f"        _v = _strip_nil(v, {self.const(defaulted, 'defaulted')})",
                   "        if _v is None:", "            raise", "        return _self_dec(_v, lim, name)"]
        else:
            dl += fl
        dl.append(f"    o = _new({c})")
        if slotted:
            for k, info in enumerate(infos):
                dl.append(f"    {self.const(getattr(cls, info.name).__set__, 'set')}(o, f{k})")
        elif _shadow_ok(cls):
            # Build a plain object with ordinary (fast) attribute stores, then give it its real class:
            # about half the cost of assigning __dict__, a third of the frozen __init__.
            dl[-1] = f"    o = _new({self.const(_shadow(cls), 'shadow')})"
            for k, info in enumerate(infos):
                dl.append(f"    o.{info.name} = f{k}")
            dl.append(f"    o.__class__ = {c}")
        else:
            items = ", ".join(f"{info.name!r}: f{k}" for k, info in enumerate(infos))
            dl.append(f"    _setattr(o, '__dict__', {{{items}}})")
        if hasattr(cls, "__post_init__"):
            dl += ["    try:", "        o.__post_init__()",
                   "    except (ValueError, TypeError, AssertionError) as e:", "        _post_init_failed(e, name)"]
        dl.append("    return o")
        dec = self.define("\n".join(dl) + "\n", "_dec")
        self.ns["_self_dec"] = dec
        return dec

    def encoder(self, cls: type) -> BodyEncoder:
        infos = fields_of(cls)
        label = getattr(cls, "TYPE", cls.__name__)
        b = ", blobs" if self.blob else ""
        el = [f"def _enc(o{b}, name={label!r}):", "    d = {}"]
        for info in infos:
            if not info.wire:
                continue
            p = f"name + {'.' + info.name!r}"
            tp = _unwrap_optional(info.type)
            body = self.enc(tp, p, "        ") + self.checks(info, p, "        ")
            body.append(f"        d[{info.name!r}] = x")
            el.append(f"    x = o.{info.name}")
            if info.optional:  # None travels as nil, so every field is always present (decoder fast path)
                el += ["    if x is None:", f"        d[{info.name!r}] = None", "    else:"]
            else:
                el.append("    if True:")
            el += body
        el.append("    return d")
        return self.define("\n".join(el) + "\n", "_enc")


    def lean_encoder(self, cls: type) -> BodyEncoder:
        """The codec's default body encoder: no per-field type checks (msgpack refuses what it cannot
        represent, and the codec then reruns the checking encoder, which converts numpy scalars or
        raises the precise FieldError), but NaN/inf, poses (finite, unit quaternion), enumerations
        and ranges are still checked. Built as one dict display."""
        infos = [i for i in fields_of(cls) if i.wire]
        label = getattr(cls, "TYPE", cls.__name__)
        el = [f"def _enc(o, blobs, name={label!r}):"]
        for k, info in enumerate(infos):
            p = f"name + {'.' + info.name!r}"
            tp = _unwrap_optional(info.type)
            if tp in (int, bool, str, bytes):
                body = []
            elif tp is float:
                body = [f"{'        '}if not (_NINF < x < _INF):", f"{'        '}    x = _to_float(x, {p})"]
            elif tp is Pose:
                # No per-number type checks: a non-number makes the sum raise TypeError (the codec then
                # reruns the checking encoder), and msgpack refuses numpy scalars the same way.
                body = [
                    "        _v = None",
                    "        if type(x) is _Pose:",
                    "            _a = x.position",
                    "            _b = x.orientation",
                    "            if type(_a) is tuple and type(_b) is tuple and len(_a) == 3 and len(_b) == 4:",
                    "                _v = _a + _b",
                    "                _a, _b, _c, _d, _e, _f, _g = _v",
                    "                if not (_NINF < _a + _b + _c + _d + _e + _f + _g < _INF",
                    "                        and _Q_LO <= _d * _d + _e * _e + _f * _f + _g * _g <= _Q_HI):",
                    "                    _v = None",
                    f"        x = _pose_enc(x, {p}) if _v is None else _v",
                ]
            elif tp is Image:
                body = [
                    "        if type(x) is _Image and type(x.data) is bytes and x.format == 'jpeg':",
                    "            _d = x.data",
                    "            if len(_d) >= _BLOB_MIN:",
                    "                blobs.append(_d)",
                    "                _d = _PLACEHOLDER",
                    "            x = {'fmt': 'jpeg', 'w': x.width, 'h': x.height, 'data': _d}",
                    "        else:",
                    f"            x = _image_enc_blob(x, blobs, {p})",
                ]
            else:
                body = self.enc(tp, p, "        ")
            body += self.checks(info, p, "        ")
            if not body:
                el.append(f"    f{k} = o.{info.name}")
                continue
            el.append(f"    x = o.{info.name}")
            el.append("    if x is not None:" if info.optional else "    if True:")
            el += body
            el.append(f"    f{k} = x")
        items = ", ".join(f"{info.name!r}: f{k}" for k, info in enumerate(infos))
        el.append(f"    return {{{items}}}")
        return self.define("\n".join(el) + "\n", "_enc")


def _shadow(cls: type) -> type:
    """A plain class with the same instance layout as ``cls`` (see _Gen.decoder)."""
    return type(f"_{cls.__name__}Builder", (), {"__module__": __name__})


def _shadow_ok(cls: type) -> bool:
    """Whether an instance of ``_shadow(cls)`` can become a ``cls`` by ``__class__`` assignment."""
    if "__slots__" in cls.__dict__ or any("__slots__" in b.__dict__ for b in cls.__mro__[1:-1]):
        return False
    try:
        o: Any = object.__new__(_shadow(cls))
        o.__class__ = cls
    except TypeError:
        return False
    return True


def _bad_str(x: Any, lim: Limits, name: str) -> typing.NoReturn:
    if type(x) is not str:
        _bad_type(x, name, "a string")
    _long("string", len(x), lim.max_string, name)


def _bad_bytes(x: Any, lim: Limits, name: str) -> typing.NoReturn:
    if type(x) is not bytes:
        _bad_type(x, name, "bytes")
    _long("byte string", len(x), lim.max_array_bytes, name)


def _strip_nil(v: dict[str, Any], defaulted: frozenset[str]) -> dict[str, Any] | None:
    """``v`` without the nil values of fields that have a default (nil = absent = the default), or None
    if it has none (the error that led here is a real one)."""
    out = {k: x for k, x in v.items() if not (x is None and k in defaulted)}
    return out if len(out) < len(v) else None


def _bad_map(x: Any, lim: Limits, name: str) -> typing.NoReturn:
    if type(x) is not dict:
        _bad_type(x, name, "a map")
    _long("map", len(x), lim.max_map, name)


# Large byte strings leave the blob encoder as this placeholder (a bin8 of 16 random bytes, none of
# them 0xc4, so the packed pattern c4 10 <16 bytes> cannot overlap itself); the codec splits the
# packed envelope on it and splices the real bytes in. See codec._splice.
BLOB_MIN = 2048
BLOB_PLACEHOLDER = bytes(b if b != 0xC4 else 0x5A for b in os.urandom(16))


def image_to_wire_blob(img: Any, blobs: list[bytes], name: str = "image") -> dict[str, Any]:
    """``image_to_wire`` with the JPEG bytes handed out through ``blobs`` (codec fast path)."""
    if type(img) is Image:
        data, w, h = img.data, img.width, img.height
        if (img.format == "jpeg" and type(data) is bytes and type(w) is int and type(h) is int
                and 0 < w <= _SIDE and 0 < h <= _SIDE and _types.jpeg_size(data) == (w, h)):
            if len(data) >= BLOB_MIN:
                blobs.append(data)
                data = BLOB_PLACEHOLDER
            return {"fmt": "jpeg", "w": w, "h": h, "data": data}
    d = image_to_wire(img, name)
    if len(d["data"]) >= BLOB_MIN:
        blobs.append(d["data"])
        d["data"] = BLOB_PLACEHOLDER
    return d


_SIDE = DEFAULT_LIMITS.max_image_side


def _codecs(cls: type) -> tuple[BodyEncoder, BodyEncoder, BodyDecoder, BodyEncoder]:
    """(checking encoder, checking blob encoder, decoder, lean blob encoder) of a dataclass, made on
    first use."""
    got = _STRUCTS.get(cls)
    if got is None:
        dec = _Gen().decoder(cls)
        got = (_Gen(False).encoder(cls), _Gen(True).encoder(cls), dec, _Gen(True).lean_encoder(cls))
        _STRUCTS[cls] = got
    return got


def struct_codec(cls: type) -> tuple[BodyEncoder, BodyDecoder]:
    """The (encode, decode) pair of a dataclass: ``encode(obj) -> dict``, ``decode(wire, limits, name)``.
    This encoder runs every check a receiver runs except the size limits."""
    enc, _, dec, _ = _codecs(cls)
    return enc, dec


def wire_encoder(cls: type, checked: bool = False) -> BodyEncoder:
    """``encode(obj, blobs) -> dict`` with large byte strings moved into ``blobs`` (see BLOB_PLACEHOLDER):
    the lean one the codec uses by default, or (``checked``) the one that runs every check."""
    c = _codecs(cls)
    return c[1] if checked else c[3]


def register_struct(cls: type) -> None:
    """Make a nested dataclass usable as a field type (done implicitly on first use too)."""
    _codecs(cls)
