"""Rigid-body maths shared by the edge, the world, guidance and the policy (numpy, xyzw quaternions).

Conventions: quaternions are (x, y, z, w), Hamilton product, active rotations; a pose is a 4×4
homogeneous matrix T that maps points from its own frame to the parent frame (T_world_wrist).
Functions accept single items or batches along the leading axes.
"""

from __future__ import annotations

import numpy as np

from egoguide.protocol.types import Pose


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    x, y, z, w = np.moveaxis(q, -1, 0)
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (…,3,3) to unit quaternion (…,4) with w ≥ 0 (Shepperd's method)."""
    r = np.asarray(r, dtype=float)
    batch = r.shape[:-2]
    r = r.reshape(-1, 3, 3)
    q = np.empty((r.shape[0], 4))
    tr = np.trace(r, axis1=1, axis2=2)
    for i in range(r.shape[0]):
        m = r[i]
        if tr[i] > 0:
            s = np.sqrt(tr[i] + 1.0) * 2
            q[i] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q[i] = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif m[1, 1] > m[2, 2]:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q[i] = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q[i] = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = quat_normalize(q)
    q[q[:, 3] < 0] *= -1
    return q.reshape(batch + (4,))


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians, 0..π) between rotations a and b."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from a (t=0) to b (t=1), shortest path."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    t = np.asarray(t, dtype=float)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    tt = t[..., None]  # one fraction per quaternion (or one for all)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-8
    wa = np.where(small, 1.0 - tt, np.sin((1.0 - tt) * theta) / np.where(small, 1.0, sin))
    wb = np.where(small, tt, np.sin(tt * theta) / np.where(small, 1.0, sin))
    return quat_normalize(wa * a + wb * b)


def make_pose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(…,3) position + (…,4) quaternion -> (…,4,4)."""
    p = np.asarray(p, dtype=float)
    r = quat_to_matrix(q)
    t = np.zeros(r.shape[:-2] + (4, 4))
    t[..., :3, :3] = r
    t[..., :3, 3] = p
    t[..., 3, 3] = 1.0
    return t


def pose_inv(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    r = t[..., :3, :3]
    out = np.zeros_like(t)
    rt = np.swapaxes(r, -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative(t_a: np.ndarray, t_b: np.ndarray) -> np.ndarray:
    """T_a^{-1} · T_b: pose b expressed in frame a (e.g. T^{H←W} = relative(T^H, T^W))."""
    return pose_inv(t_a) @ np.asarray(t_b, dtype=float)


def rot6d_from_matrix(r: np.ndarray) -> np.ndarray:
    """The continuous 6-D rotation representation (Zhou et al. 2019): the first two columns."""
    r = np.asarray(r, dtype=float)
    return np.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


def matrix_from_rot6d(d6: np.ndarray) -> np.ndarray:
    d6 = np.asarray(d6, dtype=float)
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def pose_to_matrix(p: Pose) -> np.ndarray:
    return make_pose(np.array(p.position), np.array(p.orientation))


def matrix_to_pose(t: np.ndarray) -> Pose:
    t = np.asarray(t, dtype=float)
    q = matrix_to_quat(t[:3, :3])
    return Pose(tuple(float(x) for x in t[:3, 3]), tuple(float(x) for x in q))  # type: ignore[arg-type]  # 3 + 4 numbers: a 4x4 matrix


def interpolate_pose(p0: np.ndarray, q0: np.ndarray, p1: np.ndarray, q1: np.ndarray, u: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Linear position + SLERP orientation at fraction u of the way from 0 to 1."""
    p = (1.0 - u) * np.asarray(p0, dtype=float) + u * np.asarray(p1, dtype=float)
    return p, slerp(np.asarray(q0), np.asarray(q1), u)
