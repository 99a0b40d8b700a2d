"""The gripper's tool point from the controller pose: where the hand-eye calibration is applied.

The headset tracks the Quest controller clamped to the gripper, so ``EdgeFrame.wrist_pose`` on the
wire is the controller pose T_world_controller. What the recorder stores, the guidance compares and a
policy learns is the tool point (the fingertip centre): T_world_tool = T_world_controller ·
T_controller_tool, with T_controller_tool from ``egoguide calibrate handeye`` (``handeye.json``,
``common/transform_file.py``).

Where: the workstation, at ingest (``workstation/ingest.py``), after the session log and before the
recorder and the frame consumers. So

- the wire and the session log keep the raw controller pose exactly as the headset reported it
  (``egoguide calibrate handeye --log`` reads it from there, and ``egoguide replay`` can apply a
  newer calibration to an old session: ``[ingest] tool_calibration``);
- the store holds the tool point, and every episode's metadata (``tool_calibration``: the file's
  SHA-256, ``created`` stamp, path and T_controller_tool; the catalog column of the same name; the
  LeRobot export's ``egoguide/tool_calibration_*``) says which calibration made it, so the raw
  controller pose of any stored frame is T_world_tool · T_controller_tool⁻¹ (``controller_poses``);
- an episode recorded without a calibration has ``tool_calibration = {}``: its wrist pose is the
  controller's.

The edge knows nothing of it: it pairs and interpolates the controller pose, which is what it is sent.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from egoguide.common.geometry import matrix_to_pose, pose_inv, pose_to_matrix
from egoguide.common.transform_file import TransformFile, load_transform
from egoguide.protocol import EdgeFrame


class ToolPoint:
    """T_controller_tool per rig (sender id), with a default for every other rig."""

    def __init__(self, default: TransformFile | None = None,
                 per_rig: dict[str, TransformFile] | None = None) -> None:
        self.default = default
        self.per_rig = dict(per_rig or {})
        self.applied = 0

    @classmethod
    def from_files(cls, default: str = "", per_rig: dict[str, str] | None = None) -> ToolPoint:
        """Load ``handeye.json`` files (``CalibrationError`` names the file and what is wrong)."""
        return cls(load_transform(default, "controller", "tool") if default else None,
                   {rig: load_transform(p, "controller", "tool") for rig, p in (per_rig or {}).items() if p})

    @classmethod
    def from_identity(cls, ident: dict[str, Any]) -> ToolPoint:
        """The calibration an episode or a session log recorded (its ``identity()``)."""
        if not ident or "T" not in ident:
            return cls()
        return cls(_from_identity(ident))

    def __bool__(self) -> bool:
        return self.default is not None or bool(self.per_rig)

    def for_rig(self, rig: str) -> TransformFile | None:
        return self.per_rig.get(rig, self.default)

    def apply(self, rig: str, frame: EdgeFrame) -> EdgeFrame:
        """``frame`` with its wrist pose moved from the controller to the tool point."""
        tf = self.for_rig(rig)
        if tf is None or frame.wrist_pose is None:
            return frame
        self.applied += 1
        return replace(frame, wrist_pose=matrix_to_pose(pose_to_matrix(frame.wrist_pose) @ tf.T))

    def episode_meta(self, rig: str) -> dict[str, Any]:
        """What an episode's metadata records: the calibration's identity ({} = raw controller pose)."""
        tf = self.for_rig(rig)
        return {"tool_calibration": tf.identity() if tf is not None else {}}

    def identities(self) -> dict[str, Any]:
        """Every calibration in force (for the session log's description of the session)."""
        return {"default": self.default.identity() if self.default is not None else {},
                "rigs": {r: tf.identity() for r, tf in self.per_rig.items()}}

    @classmethod
    def from_identities(cls, d: dict[str, Any]) -> ToolPoint:
        rigs: dict[str, Any] = d["rigs"] if isinstance(d.get("rigs"), dict) else {}
        default: dict[str, Any] = d["default"] if isinstance(d.get("default"), dict) else {}
        return cls(_from_identity(default) if default.get("T") else None,
                   {r: _from_identity(i) for r, i in rigs.items() if isinstance(i, dict) and i.get("T")})


def _from_identity(ident: dict[str, Any]) -> TransformFile:
    T = np.asarray(ident["T"], dtype=np.float64).reshape(4, 4)
    return TransformFile("controller", "tool", T, str(ident.get("created", "")), {}, str(ident.get("path", "")),
                         str(ident.get("sha256", "")))


def controller_poses(wrist_pose: np.ndarray, tool_calibration: dict[str, Any]) -> np.ndarray:
    """The raw controller poses (N, 7: x y z qx qy qz qw) of stored tool-point poses, through the
    calibration the episode records (``tool_calibration``; {} = they are the controller's already)."""
    from egoguide.common.geometry import make_pose, matrix_to_quat

    P = np.asarray(wrist_pose, dtype=np.float64)
    if not tool_calibration or "T" not in tool_calibration:
        return P.copy()
    Tinv = pose_inv(np.asarray(tool_calibration["T"], dtype=np.float64))
    M = make_pose(P[:, :3], P[:, 3:7]) @ Tinv
    out = np.empty_like(P)
    out[:, :3] = M[:, :3, 3]
    out[:, 3:7] = np.array([matrix_to_quat(m[:3, :3]) for m in M]).reshape(-1, 4)
    return out
