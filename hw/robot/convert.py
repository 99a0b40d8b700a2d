"""Pose representations the robot SDKs speak, to and from ours.

Ours (protocol and ``common.geometry``): position in metres, unit quaternion (x, y, z, w), Hamilton,
active, 4×4 matrices mapping tool-frame points into the base frame.

- Flexiv RDK: ``[x, y, z, qw, qx, qy, qz]`` (metres, scalar-first quaternion), for
  ``RobotStates.tcp_pose`` and ``SendCartesianMotionForce``.
- UR RTDE: ``[x, y, z, rx, ry, rz]`` (metres, rotation vector = unit axis × angle in radians), for
  ``getActualTCPPose`` and ``servoL``.

Getting the quaternion order wrong gives a valid-looking pose with the wrong orientation, which is the
kind of mistake a robot turns into a collision, so every conversion here is explicit and tested.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from egoguide.common.geometry import matrix_to_pose, pose_to_matrix, quat_normalize
from egoguide.protocol.types import Pose

PoseLike = Pose | np.ndarray | Sequence[float]


def xyzw_to_wxyz(q: Sequence[float] | np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: Sequence[float] | np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_to_rotvec(q_xyzw: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> rotation vector with angle in [0, π]."""
    q = quat_normalize(np.asarray(q_xyzw, dtype=float))
    if q[3] < 0:  # same rotation, the hemisphere whose angle is ≤ π
        q = -q
    v = q[:3]
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return 2.0 * v / q[3]  # first order: exact to rounding for tiny angles
    angle = 2.0 * math.atan2(s, float(q[3]))
    return v / s * angle


def rotvec_to_quat(rv: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation vector -> unit quaternion (x, y, z, w) with w ≥ 0."""
    rv = np.asarray(rv, dtype=float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        # first-order term keeps tiny rotations exact to rounding
        q = np.array([rv[0] / 2, rv[1] / 2, rv[2] / 2, 1.0])
    else:
        axis = rv / angle
        q = np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])
    q = quat_normalize(q)
    return -q if q[3] < 0 else q


def as_pose(p: PoseLike) -> Pose:
    """A ``Pose``, a 4×4 matrix or a 7-vector ``[x, y, z, qx, qy, qz, qw]`` -> ``Pose``."""
    if isinstance(p, Pose):
        return p
    a = np.asarray(p, dtype=float)
    if a.shape == (4, 4):
        return matrix_to_pose(a)
    if a.shape == (7,):
        q = quat_normalize(a[3:])
        return Pose((float(a[0]), float(a[1]), float(a[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
    raise ValueError(f"a pose is a Pose, a 4x4 matrix or [x,y,z,qx,qy,qz,qw]; got shape {a.shape}")


def as_matrix(p: PoseLike) -> np.ndarray:
    return pose_to_matrix(as_pose(p))


def pose_to_flexiv(p: PoseLike) -> list[float]:
    pose = as_pose(p)
    x, y, z = pose.position
    qx, qy, qz, qw = pose.orientation
    return [float(x), float(y), float(z), float(qw), float(qx), float(qy), float(qz)]


def flexiv_to_pose(v: Sequence[float]) -> Pose:
    a = np.asarray(v, dtype=float)
    if a.shape != (7,):
        raise ValueError(f"a Flexiv pose is [x,y,z,qw,qx,qy,qz]; got {len(a)} values")
    q = quat_normalize(wxyz_to_xyzw(a[3:]))
    return Pose((float(a[0]), float(a[1]), float(a[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def pose_to_ur(p: PoseLike) -> list[float]:
    pose = as_pose(p)
    rv = quat_to_rotvec(pose.orientation)
    return [float(pose.position[0]), float(pose.position[1]), float(pose.position[2]),
            float(rv[0]), float(rv[1]), float(rv[2])]


def ur_to_pose(v: Sequence[float]) -> Pose:
    a = np.asarray(v, dtype=float)
    if a.shape != (6,):
        raise ValueError(f"a UR pose is [x,y,z,rx,ry,rz]; got {len(a)} values")
    q = rotvec_to_quat(a[3:])
    return Pose((float(a[0]), float(a[1]), float(a[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


__all__ = ["PoseLike", "xyzw_to_wxyz", "wxyz_to_xyzw", "quat_to_rotvec", "rotvec_to_quat", "as_pose",
           "as_matrix", "pose_to_flexiv", "flexiv_to_pose", "pose_to_ur", "ur_to_pose"]
