"""Messages as JSON-able values and back, for the CLI, the golden vectors and the dashboard.

The JSON form of a body maps each field name to: a JSON number/string/bool/null for scalars; a list of 7
numbers for a ``Pose``; ``{"fmt", "w", "h", "data_b64"}`` for an ``Image``; ``{"dtype", "shape",
"values"}`` for an array; ``{"b64"}`` for bytes. ``from_jsonable`` is its exact inverse (floats survive
JSON unchanged: Python writes the shortest repr that reads back to the same double).
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import typing
from typing import Any

import numpy as np

from egoguide.protocol.schema import _unwrap_optional, fields_of
from egoguide.protocol.types import Image, Pose


def to_jsonable(v: Any, images: str = "base64") -> Any:
    """``images``: "base64" keeps every byte (golden vectors); "summary" prints size and sha256 prefix."""
    if isinstance(v, Pose):
        return [*v.position, *v.orientation]
    if isinstance(v, Image):
        d: dict[str, Any] = {"fmt": v.format, "w": v.width, "h": v.height}
        if images == "base64":
            d["data_b64"] = base64.b64encode(v.data).decode()
        else:
            d["bytes"] = len(v.data)
            d["sha256"] = hashlib.sha256(v.data).hexdigest()[:16]
        return d
    if isinstance(v, np.ndarray):
        return {"dtype": v.dtype.str, "shape": list(v.shape), "values": v.tolist()}
    if isinstance(v, bytes):
        return {"b64": base64.b64encode(v).decode()} if images == "base64" else {"bytes": len(v)}
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: to_jsonable(getattr(v, f.name), images) for f in dataclasses.fields(v)}
    if isinstance(v, list | tuple):
        return [to_jsonable(x, images) for x in v]
    if isinstance(v, dict):
        return {k: to_jsonable(x, images) for k, x in v.items()}
    if isinstance(v, bool) or v is None or isinstance(v, str | float):
        return v
    if isinstance(v, int):
        return int(v)  # IntFlag masks as plain numbers
    return v


def envelope_to_jsonable(env: Any, images: str = "base64") -> dict[str, Any]:
    """An ``Envelope`` as the JSON object of the golden vectors and ``egoguide protocol``."""
    return {
        "version": list(env.version), "type": env.type, "sender": env.sender, "epoch": env.epoch,
        "seq": env.seq, "t_ns": env.t_ns, "clock": env.clock, "authenticated": env.authenticated,
        "body": to_jsonable(env.msg, images=images),
    }


def _from(tp: Any, v: Any, where: str) -> Any:
    if v is None:
        return None
    tp = _unwrap_optional(tp)
    origin = typing.get_origin(tp)
    if tp is Pose:
        if not (isinstance(v, list) and len(v) == 7):
            raise ValueError(f"{where}: a pose is a list of 7 numbers")
        return Pose(tuple(float(x) for x in v[:3]), tuple(float(x) for x in v[3:]))  # type: ignore[arg-type]  # 3 + 4 numbers: the length is checked above
    if tp is Image:
        return Image(base64.b64decode(v["data_b64"]), int(v["w"]), int(v["h"]), v.get("fmt", "jpeg"))
    if tp is np.ndarray:
        return np.array(v["values"], dtype=np.dtype(v["dtype"])).reshape(v["shape"])
    if tp is bytes:
        return base64.b64decode(v["b64"])
    if tp is float:
        return float(v)
    if tp in (int, bool, str):
        if type(v) is not tp:
            raise ValueError(f"{where}: expected {tp.__name__}, got {type(v).__name__}")
        return v
    if origin is list:
        (item,) = typing.get_args(tp)
        return [_from(item, x, f"{where}[{i}]") for i, x in enumerate(v)]
    if origin is dict:
        _, vt = typing.get_args(tp)
        return {k: _from(vt, x, f"{where}[{k!r}]") for k, x in v.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_jsonable(tp, v, where)
    raise TypeError(f"{where}: unsupported type {tp!r}")


def from_jsonable(cls: type, obj: dict[str, Any], where: str = "") -> Any:
    """Build a message (or nested dataclass) of type ``cls`` from its JSON form (keys not fields of
    ``cls`` are ignored, absent ones take their defaults)."""
    kw = {}
    for info in fields_of(cls):
        if info.wire and info.name in obj:
            kw[info.name] = _from(info.type, obj[info.name], f"{where or cls.__name__}.{info.name}")
    return cls(**kw)
