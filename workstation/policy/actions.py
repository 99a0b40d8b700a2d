"""The wrist-relative action convention and the low-dimensional observation features (numpy, float64).

An action chunk at frame t holds, for each step k, the wrist pose at frame t + offset + k expressed in the
*current* wrist frame, ``T_rel = (T^W_t)^{-1} T^W_{t+offset+k}``, as translation (3) + 6-D rotation (6),
and the absolute gripper width (1): 10 numbers per step (UMI's relative convention; openpi keeps the
gripper absolute too). Going back to absolute targets is ``T^W_t · T_rel``. All pose maths is
``egoguide.common.geometry``; this module only arranges it.
"""

from __future__ import annotations

import numpy as np

from egoguide.common.geometry import make_pose, matrix_from_rot6d, relative, rot6d_from_matrix

POSE9 = 9  # translation + 6-D rotation


def pose7_to_matrix(p7: np.ndarray) -> np.ndarray:
    """(…,7) xyz + qxyzw -> (…,4,4)."""
    p7 = np.asarray(p7, dtype=np.float64)
    return make_pose(p7[..., :3], p7[..., 3:7])


def pose9(t: np.ndarray) -> np.ndarray:
    """(…,4,4) -> (…,9): translation + the first two rotation columns."""
    t = np.asarray(t, dtype=np.float64)
    return np.concatenate([t[..., :3, 3], rot6d_from_matrix(t[..., :3, :3])], axis=-1)


def matrix_from_pose9(v: np.ndarray) -> np.ndarray:
    """(…,9) -> (…,4,4); the 6-D part is Gram–Schmidt orthonormalised, so any network output is valid."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (4, 4))
    out[..., :3, :3] = matrix_from_rot6d(v[..., 3:9])
    out[..., :3, 3] = v[..., :3]
    out[..., 3, 3] = 1.0
    return out


def to_relative(t_cur: np.ndarray, t_future: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Absolute future wrist poses (…,K,4,4) and widths (…,K) -> wrist-relative actions (…,K,10)."""
    rel = relative(np.asarray(t_cur, dtype=np.float64)[..., None, :, :], t_future)
    return np.concatenate([pose9(rel), np.asarray(width, dtype=np.float64)[..., None]], axis=-1)


def to_absolute(t_cur: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wrist-relative actions (…,K,10) -> absolute target poses (…,K,4,4) and gripper widths (…,K)."""
    a = np.asarray(actions, dtype=np.float64)
    rel = matrix_from_pose9(a[..., :POSE9])
    return np.asarray(t_cur, dtype=np.float64)[..., None, :, :] @ rel, a[..., POSE9].copy()


# --- observation features ------------------------------------------------------------------------------

def wrist_state(t_wrist: np.ndarray, width: np.ndarray, world: bool = True) -> np.ndarray:
    """Base-policy low-dim state from the last F frames, oldest first: (…,F,4,4), (…,F) -> (…,D).

    The earlier frames relative to the current one (a velocity cue that is independent of where the
    collection frame is), the gripper widths, and, with ``world``, the poses in the collection frame
    (T^W of the paper's eq. 1).
    """
    t_wrist = np.asarray(t_wrist, dtype=np.float64)
    width = np.asarray(width, dtype=np.float64)
    cur = t_wrist[..., -1, :, :]
    parts = []
    if world:
        parts.append(pose9(t_wrist).reshape(t_wrist.shape[:-3] + (-1,)))
    if t_wrist.shape[-3] > 1:
        past = relative(cur[..., None, :, :], t_wrist[..., :-1, :, :])
        parts.append(pose9(past).reshape(t_wrist.shape[:-3] + (-1,)))
    parts.append(width)
    return np.concatenate(parts, axis=-1)


def wrist_state_dim(frames: int, world: bool = True) -> int:
    return (POSE9 * frames if world else 0) + POSE9 * (frames - 1) + frames


def head_state(t_head: np.ndarray, t_wrist: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Egocentric-branch state: T^{H←W} = (T^H)^{-1} T^W per frame, and the widths: (…,F,4,4)x2, (…,F)."""
    hw = relative(np.asarray(t_head, dtype=np.float64), np.asarray(t_wrist, dtype=np.float64))
    return np.concatenate([pose9(hw).reshape(hw.shape[:-3] + (-1,)), np.asarray(width, np.float64)], axis=-1)


def head_state_dim(frames: int) -> int:
    return POSE9 * frames + frames
