"""The last line of safety, as pure functions: every target the robot bridge sends to an arm has been
through ``clip_target`` (and every control-cycle setpoint through ``rate_limit``).

Limits, in the robot base frame:

- a workspace box and a table-height floor (the tool point stays ``min_clearance_m`` above the
  table), applied first so a target outside is pulled onto the box;
- per-step translation and rotation limits between consecutive targets (one policy step), and
  per-second limits (speed) given the targets' times, measured from the previous target, so the
  clipped target lies on the segment from the previous one towards the request: a wild target
  moves the arm a bounded amount in the right direction rather than not at all or too far;
- the gripper range;
- target-time sanity (increasing, not too far ahead; see ``check_command_times``).

Each function returns what it changed as clip kinds (``CLIP_KINDS``) so the bridge can count every
clip. Nothing here does I/O or keeps state; the runner may apply the same limits before sending.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from egoguide.common.geometry import quat_angle, quat_normalize, slerp

CLIP_KINDS = ("workspace", "floor", "step_translation", "step_rotation", "speed_translation", "speed_rotation",
              "gripper")


class SafetyConfigError(ValueError):
    pass


@dataclass(frozen=True)
class SafetyLimits:
    """Defaults suit a table-mounted 7-DoF arm with the table top at z = 0; set them for your cell."""

    workspace_min: tuple[float, float, float] = (0.15, -0.45, 0.0)  # metres, base frame
    workspace_max: tuple[float, float, float] = (0.80, 0.45, 0.60)
    table_z_m: float = 0.0  # table surface height in the base frame
    min_clearance_m: float = 0.01  # the tool point stays at least this far above the table
    max_step_m: float = 0.05  # between consecutive targets
    max_step_rad: float = 0.35
    max_speed_m_s: float = 0.25
    max_speed_rad_s: float = 1.2
    gripper_min_m: float = 0.0
    gripper_max_m: float = 0.09
    max_horizon_s: float = 2.0  # targets and deadlines further ahead than this are refused
    max_targets: int = 64  # targets in one command

    def validate(self) -> None:
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise SafetyConfigError("workspace_min and workspace_max must be [x, y, z] in metres")
        if not (lo < hi).all():
            raise SafetyConfigError(f"workspace_min {tuple(lo)} must be below workspace_max {tuple(hi)} on every axis")
        if not math.isfinite(self.table_z_m) or self.floor_z >= hi[2]:
            raise SafetyConfigError(f"the floor (table_z_m + min_clearance_m = {self.floor_z:g} m) must be below "
                                    f"workspace_max z = {hi[2]:g} m")
        for name in ("min_clearance_m",):
            if not (0.0 <= getattr(self, name) <= 0.5):
                raise SafetyConfigError(f"{name} must be within 0..0.5 m")
        for name, top in (("max_step_m", 0.5), ("max_step_rad", math.pi), ("max_speed_m_s", 2.0),
                          ("max_speed_rad_s", 6.0), ("max_horizon_s", 30.0)):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 < v <= top):
                raise SafetyConfigError(f"{name} must be within (0, {top:g}], not {v!r}")
        if not (0.0 <= self.gripper_min_m < self.gripper_max_m <= 0.5):
            raise SafetyConfigError("gripper range must satisfy 0 <= gripper_min_m < gripper_max_m <= 0.5 m")
        if not (1 <= self.max_targets <= 1024):
            raise SafetyConfigError("max_targets must be within 1..1024")

    @property
    def floor_z(self) -> float:
        return self.table_z_m + self.min_clearance_m


@dataclass(frozen=True)
class Setpoint:
    """Tool position (m), orientation (unit quaternion xyzw), gripper width (m), in the base frame."""

    p: np.ndarray
    q: np.ndarray
    g: float

    @classmethod
    def of(cls, p: object, q: object, g: float) -> Setpoint:
        return cls(np.asarray(p, dtype=float).reshape(3).copy(), quat_normalize(np.asarray(q, dtype=float).reshape(4)),
                   float(g))

    def distance(self, other: Setpoint) -> tuple[float, float]:
        """(translation m, rotation rad) from ``other`` to this."""
        return float(np.linalg.norm(self.p - other.p)), float(quat_angle(self.q, other.q))


@dataclass
class Clipped:
    setpoint: Setpoint
    kinds: list[str] = field(default_factory=list)

    @property
    def clipped(self) -> bool:
        return bool(self.kinds)


def clip_gripper(g: float, lim: SafetyLimits) -> tuple[float, bool]:
    c = min(max(g, lim.gripper_min_m), lim.gripper_max_m)
    return c, c != g


def clip_workspace(p: np.ndarray, lim: SafetyLimits) -> tuple[np.ndarray, list[str]]:
    """Project onto the workspace box; the floor raises z separately (and is counted separately)."""
    kinds = []
    lo = np.asarray(lim.workspace_min, float)
    hi = np.asarray(lim.workspace_max, float)
    c = np.clip(p, lo, hi)
    if not np.array_equal(c, p):
        kinds.append("workspace")
    if c[2] < lim.floor_z:
        c = c.copy()
        c[2] = lim.floor_z
        kinds.append("floor")
    return c, kinds


def limit_translation(p_prev: np.ndarray, p: np.ndarray, max_d: float) -> tuple[np.ndarray, bool]:
    d = p - p_prev
    n = float(np.linalg.norm(d))
    if n <= max_d:
        return p, False
    return p_prev + d * (max_d / n), True


def limit_rotation(q_prev: np.ndarray, q: np.ndarray, max_a: float) -> tuple[np.ndarray, bool]:
    a = float(quat_angle(q_prev, q))
    if a <= max_a:
        return q, False
    return slerp(q_prev, q, max_a / a), True


def clip_target(prev: Setpoint, target: Setpoint, dt_s: float | None, lim: SafetyLimits) -> Clipped:
    """Clip ``target`` that follows ``prev`` by ``dt_s`` seconds (None: no speed limit, step limits only).

    Order: gripper range, workspace box and floor, per-step limits, per-second limits. The box comes
    first so that, when ``prev`` is inside it, the result is too (the box is convex and the step
    limits only move a point towards ``prev``); when ``prev`` is outside (an arm parked out of the
    box), the arm moves towards the box by at most one step rather than jumping onto it.
    """
    kinds: list[str] = []
    g, gc = clip_gripper(target.g, lim)
    if gc:
        kinds.append("gripper")
    p, ws = clip_workspace(target.p, lim)
    kinds += ws
    p, c = limit_translation(prev.p, p, lim.max_step_m)
    if c:
        kinds.append("step_translation")
    q, c = limit_rotation(prev.q, target.q, lim.max_step_rad)
    if c:
        kinds.append("step_rotation")
    if dt_s is not None:
        dt = max(dt_s, 0.0)
        p, c = limit_translation(prev.p, p, lim.max_speed_m_s * dt)
        if c:
            kinds.append("speed_translation")
        q, c = limit_rotation(prev.q, q, lim.max_speed_rad_s * dt)
        if c:
            kinds.append("speed_rotation")
    return Clipped(Setpoint(p, q, g), kinds)


def rate_limit(prev: Setpoint, desired: Setpoint, dt_s: float, lim: SafetyLimits, slack: float = 1.05) -> Clipped:
    """The per-control-cycle speed limit on the setpoint stream (the box and floor too, in case the
    setpoint was produced by anything other than ``clip_target``). ``slack`` absorbs rounding so a
    trajectory already within the limits is not reported as clipped."""
    kinds: list[str] = []
    p, ws = clip_workspace(desired.p, lim)
    kinds += ws
    dt = max(dt_s, 0.0)
    p, c = limit_translation(prev.p, p, lim.max_speed_m_s * dt * slack)
    if c:
        kinds.append("speed_translation")
    q, c = limit_rotation(prev.q, desired.q, lim.max_speed_rad_s * dt * slack)
    if c:
        kinds.append("speed_rotation")
    g, gc = clip_gripper(desired.g, lim)
    if gc:
        kinds.append("gripper")
    return Clipped(Setpoint(p, q, g), kinds)


def check_command_times(target_times_ns: list[int], now_ns: int, deadline_ns: int, lim: SafetyLimits) -> str | None:
    """Why a command's timing is unacceptable (a refusal reason), or None.

    ``stale``: its deadline has passed; ``deadline_too_far``/``target_too_far``: beyond the horizon
    (a deadline years ahead would defeat the watchdog); ``targets_not_increasing``;
    ``too_many_targets``; ``targets_in_past``: every target is already due."""
    horizon = int(lim.max_horizon_s * 1e9)
    if deadline_ns <= now_ns:
        return "stale"
    if deadline_ns > now_ns + horizon:
        return "deadline_too_far"
    if len(target_times_ns) > lim.max_targets:
        return "too_many_targets"
    for a, b in zip(target_times_ns, target_times_ns[1:], strict=False):
        if b <= a:
            return "targets_not_increasing"
    if target_times_ns and target_times_ns[-1] > now_ns + horizon:
        return "target_too_far"
    if target_times_ns and target_times_ns[-1] <= now_ns:
        return "targets_in_past"
    return None


__all__ = ["SafetyLimits", "SafetyConfigError", "Setpoint", "Clipped", "CLIP_KINDS", "clip_gripper",
           "clip_workspace", "limit_translation", "limit_rotation", "clip_target", "rate_limit",
           "check_command_times"]
