"""The transform file (``egoguide-transform``): one rigid transform between two named frames.

``egoguide calibrate handeye`` writes ``handeye.json`` (``T_controller_tool``: the gripper's tool point
in the Quest controller's frame); the workstation loads it at ingest to turn the controller pose T^W
into the tool point (``workstation/ingest.py``). The format lives here, with the other calibration
files the services load, so a service reads it without the calibration suite.

    {"format": "egoguide-transform", "version": 1, "parent": "controller", "child": "tool",
     "T": [[...4 numbers...] x 4], "created": "2025-06-01T10:00:00Z", "meta": {...}}

``T`` maps points of frame ``child`` into frame ``parent`` (T_parent_child). ``identity()`` is what
each episode records of the calibration it was recorded with: the SHA-256 of the file's bytes, its
``created`` stamp and the transform itself.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.camera_model import CalibrationError
from egoguide.common.geometry import pose_inv
from egoguide.common.latency_file import read_format_file  # the shared small-JSON-file reader

TRANSFORM_FORMAT = "egoguide-transform"
TRANSFORM_VERSION = 1


@dataclass
class TransformFile:
    """``T`` maps points of frame ``child`` into frame ``parent`` (T_parent_child)."""

    parent: str
    child: str
    T: np.ndarray
    created: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    path: str = ""  # where it was read from ("" when made in memory)
    sha256: str = ""  # of the file's bytes as read ("" when made in memory)

    def to_dict(self) -> dict[str, Any]:
        return {"format": TRANSFORM_FORMAT, "version": TRANSFORM_VERSION, "parent": self.parent,
                "child": self.child, "T": [[float(v) for v in row] for row in self.T],
                "created": self.created or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "meta": self.meta}

    def identity(self) -> dict[str, Any]:
        """What an episode keeps of the calibration it was recorded with."""
        return {"sha256": self.sha256, "created": self.created, "path": self.path,
                "parent": self.parent, "child": self.child, "T": [[float(v) for v in row] for row in self.T]}


def save_transform(path: str | os.PathLike[str], tf: TransformFile) -> Path:
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(tf.to_dict(), indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, p)
    return p


def load_transform(path: str | os.PathLike[str], parent: str | None = None, child: str | None = None
                   ) -> TransformFile:
    """Read a transform file; with ``parent``/``child`` given, the file must be that transform (its
    inverse is accepted too and inverted)."""
    p = Path(path)
    try:
        d, raw = read_format_file(p, TRANSFORM_FORMAT, TRANSFORM_VERSION)
    except FileNotFoundError as e:  # a named transform must exist
        raise CalibrationError(f"{p}: cannot read: {e.strerror or e}") from None
    T = d.get("T")
    if not (isinstance(T, list) and len(T) == 4 and all(isinstance(r, list) and len(r) == 4 for r in T)):
        raise CalibrationError(f"{p}: T must be a 4×4 list of lists")
    try:
        M = np.array(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{p}: T must hold numbers") from None
    R = M[:3, :3]
    if (not np.all(np.isfinite(M)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6
            or np.abs(M[3] - [0, 0, 0, 1]).max() > 0):
        raise CalibrationError(f"{p}: T is not a rigid transform")
    par, ch = d.get("parent"), d.get("child")
    if not isinstance(par, str) or not isinstance(ch, str):
        raise CalibrationError(f"{p}: parent and child must be frame names")
    meta: dict[str, Any] = d["meta"] if isinstance(d.get("meta"), dict) else {}
    digest = hashlib.sha256(raw).hexdigest()
    tf = TransformFile(par, ch, M, str(d.get("created", "")), meta, str(p), digest)
    if parent is not None and child is not None and (par, ch) != (parent, child):
        if (par, ch) == (child, parent):
            return TransformFile(parent, child, pose_inv(M), tf.created, meta, str(p), digest)
        raise CalibrationError(f"{p}: holds T_{par}_{ch}, not T_{parent}_{child}")
    return tf


__all__ = ["TRANSFORM_FORMAT", "TRANSFORM_VERSION", "TransformFile", "load_transform", "save_transform"]
