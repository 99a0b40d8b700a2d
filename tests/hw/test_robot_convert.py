"""Pose representations for the robot SDKs: Flexiv's [x,y,z,qw,qx,qy,qz], UR's rotation vectors, and
ours (xyzw). A swapped quaternion order is a plausible-looking wrong pose, so check them against
independent rotation maths (matrices from axis-angle by Rodrigues' formula)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from egoguide.common.geometry import quat_to_matrix
from egoguide.hw.robot.convert import (
    as_pose,
    flexiv_to_pose,
    pose_to_flexiv,
    pose_to_ur,
    quat_to_rotvec,
    rotvec_to_quat,
    ur_to_pose,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)
from egoguide.protocol.types import Pose


def rodrigues(rv: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(rv))
    if th < 1e-15:
        return np.eye(3)
    k = rv / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def test_quaternion_order_swaps():
    q = np.array([0.1, 0.2, 0.3, 0.9])
    assert xyzw_to_wxyz(q).tolist() == [0.9, 0.1, 0.2, 0.3]
    assert wxyz_to_xyzw([0.9, 0.1, 0.2, 0.3]).tolist() == [0.1, 0.2, 0.3, 0.9]


def test_known_rotations():
    # 90 degrees about z: quaternion (0, 0, sin45, cos45), rotation vector (0, 0, pi/2)
    q = [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)]
    assert np.allclose(quat_to_rotvec(q), [0, 0, math.pi / 2])
    assert np.allclose(rotvec_to_quat([0, 0, math.pi / 2]), q)
    # Flexiv wants scalar first
    p = Pose((0.5, 0.1, 0.3), (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    assert np.allclose(pose_to_flexiv(p), [0.5, 0.1, 0.3, math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
    assert np.allclose(pose_to_ur(p), [0.5, 0.1, 0.3, 0.0, 0.0, math.pi / 2])
    # tool pointing down (180 degrees about x), as a UR pendant shows it: rx = pi
    down = Pose((0.4, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0))
    assert np.allclose(pose_to_ur(down), [0.4, 0.0, 0.2, math.pi, 0.0, 0.0])
    assert np.allclose(pose_to_flexiv(down)[3:], [0.0, 1.0, 0.0, 0.0])


def test_identity_and_tiny_rotations():
    assert np.allclose(quat_to_rotvec([0, 0, 0, 1]), 0)
    assert np.allclose(rotvec_to_quat([0, 0, 0]), [0, 0, 0, 1])
    tiny = np.array([1e-13, -2e-13, 3e-13])
    assert np.allclose(quat_to_rotvec(rotvec_to_quat(tiny)), tiny, atol=1e-18)


def test_angle_stays_within_pi_for_either_hemisphere():
    q = rotvec_to_quat([0.0, 0.0, 3.0])
    for qq in (q, -q):  # -q is the same rotation
        rv = quat_to_rotvec(qq)
        assert np.linalg.norm(rv) <= math.pi + 1e-12
        assert np.allclose(rodrigues(rv), quat_to_matrix(q))


def test_flexiv_and_ur_shapes_are_checked():
    with pytest.raises(ValueError):
        flexiv_to_pose([0, 0, 0, 1, 0, 0])
    with pytest.raises(ValueError):
        ur_to_pose([0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError):
        as_pose(np.zeros((3, 3)))


def test_as_pose_accepts_matrix_and_vector():
    m = np.eye(4)
    m[:3, :3] = rodrigues(np.array([0.3, -0.2, 0.1]))
    m[:3, 3] = [0.1, 0.2, 0.3]
    p = as_pose(m)
    assert np.allclose(p.as_matrix(), m)
    p2 = as_pose([0.1, 0.2, 0.3, *p.orientation])
    assert np.allclose(p2.as_matrix(), m)


vec = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.tuples(vec, vec, vec), st.tuples(vec, vec, vec))
def test_round_trips_match_rodrigues(rv, pos):
    rv = np.array(rv)
    if np.linalg.norm(rv) > math.pi - 1e-6:  # keep the representation unique for the comparison
        rv = rv / np.linalg.norm(rv) * (math.pi - 1e-3)
    q = rotvec_to_quat(rv)
    assert np.allclose(quat_to_matrix(q), rodrigues(rv), atol=1e-9)
    assert np.allclose(quat_to_rotvec(q), rv, atol=1e-9)
    ur = [*pos, *rv]
    pose = ur_to_pose(ur)
    assert np.allclose(pose_to_ur(pose), ur, atol=1e-9)
    fx = pose_to_flexiv(pose)
    assert np.allclose(quat_to_matrix(wxyz_to_xyzw(fx[3:])), rodrigues(rv), atol=1e-9)
    back = flexiv_to_pose(fx)
    assert np.allclose(back.as_matrix(), pose.as_matrix(), atol=1e-9)
