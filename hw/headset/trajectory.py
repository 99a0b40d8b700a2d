"""A plausible head and hand motion as a deterministic function of time, for the headset emulator.

Sums of slow sinusoids: the head sways a few centimetres and looks down at the table, turning a
little; the hand reaches over a ~50 cm workspace at up to about 0.5 m/s and turns the wrist. Being a
pure function of the headset clock, the benchmarks can ask for the true pose at any instant.
World frame: y up, metres; the table is around y = 0.8 in front of the demonstrator (-z).
"""

from __future__ import annotations

import math

import numpy as np

from egoguide.common.geometry import quat_mul, quat_normalize
from egoguide.protocol import Pose

TAU = 2 * math.pi


def _axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    s = math.sin(angle / 2)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2)])


def _ypr(yaw: float, pitch: float, roll: float) -> np.ndarray:
    q = quat_mul(_axis_angle((0, 1, 0), yaw), _axis_angle((1, 0, 0), pitch))
    return quat_normalize(quat_mul(q, _axis_angle((0, 0, 1), roll)))


class Trajectory:
    """``head(t)`` and ``wrist(t)`` -> (position (3,), quaternion xyzw (4,)); ``t`` in seconds."""

    def __init__(self, seed: int = 0) -> None:
        g = np.random.default_rng(seed)
        self._ph = g.uniform(0, TAU, 16)  # phases: a seed gives a different but equally smooth motion

    def head(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        ph = self._ph
        p = np.array([0.05 * math.sin(TAU * 0.13 * t + ph[0]),
                      1.60 + 0.02 * math.sin(TAU * 0.21 * t + ph[1]),
                      0.03 * math.sin(TAU * 0.17 * t + ph[2])])
        q = _ypr(0.30 * math.sin(TAU * 0.10 * t + ph[3]), -0.45 + 0.10 * math.sin(TAU * 0.15 * t + ph[4]),
                 0.05 * math.sin(TAU * 0.12 * t + ph[5]))
        return p, q

    def wrist(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        ph = self._ph
        p = np.array([0.25 * math.sin(TAU * 0.23 * t + ph[6]),
                      0.95 + 0.10 * math.sin(TAU * 0.41 * t + ph[7]),
                      -0.40 + 0.15 * math.sin(TAU * 0.19 * t + ph[8])])
        q = _ypr(0.80 * math.sin(TAU * 0.15 * t + ph[9]), 0.30 * math.sin(TAU * 0.27 * t + ph[10]),
                 0.50 * math.sin(TAU * 0.20 * t + ph[11]))
        return p, q

    def wrist_velocity(self, t: float, h: float = 1e-4) -> np.ndarray:
        return (self.wrist(t + h)[0] - self.wrist(t - h)[0]) / (2 * h)

    @staticmethod
    def pose(pq: tuple[np.ndarray, np.ndarray]) -> Pose:
        p, q = pq
        return Pose((float(p[0]), float(p[1]), float(p[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
