"""Messages as JSON-able values, for the CLI, the golden vectors and the dashboard."""

from __future__ import annotations

import base64
import dataclasses
import hashlib
from typing import Any

import numpy as np

from .types import Image, Pose


def to_jsonable(v: Any, images: str = "base64") -> Any:
    """``images``: "base64" keeps every byte (golden vectors); "summary" prints size and sha256 prefix."""
    if isinstance(v, Pose):
        return v.to_list()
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
    return v
