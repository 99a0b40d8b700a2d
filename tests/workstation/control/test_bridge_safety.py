"""Every safety limit clips (and says so), and a target within all limits passes untouched."""

from __future__ import annotations

import math

import numpy as np
import pytest

from egoguide.common.geometry import quat_angle
from egoguide.hw.robot.convert import rotvec_to_quat
from egoguide.workstation.control.safety import (
    SafetyConfigError,
    SafetyLimits,
    Setpoint,
    check_command_times,
    clip_target,
    rate_limit,
)

LIM = SafetyLimits(workspace_min=(0.2, -0.4, 0.0), workspace_max=(0.8, 0.4, 0.6), table_z_m=0.05,
                   min_clearance_m=0.01, max_step_m=0.05, max_step_rad=0.3, max_speed_m_s=0.25,
                   max_speed_rad_s=1.0, gripper_min_m=0.0, gripper_max_m=0.09)
DOWN = np.array([1.0, 0.0, 0.0, 0.0])
HOME = Setpoint.of([0.5, 0.0, 0.3], DOWN, 0.05)


def sp(p, q=DOWN, g=0.05):
    return Setpoint.of(p, q, g)


def test_within_limits_passes_untouched():
    want = sp([0.52, 0.01, 0.29], rotvec_to_quat([math.pi, 0, 0.1]), 0.04)
    c = clip_target(HOME, want, 0.1, LIM)
    assert c.kinds == []
    assert np.array_equal(c.setpoint.p, want.p) and np.allclose(c.setpoint.q, want.q) and c.setpoint.g == 0.04


@pytest.mark.parametrize("p,expect", [
    ([0.9, 0.0, 0.3], [0.8, 0.0, 0.3]),
    ([0.1, 0.0, 0.3], [0.2, 0.0, 0.3]),
    ([0.5, 0.5, 0.3], [0.5, 0.4, 0.3]),
    ([0.5, -0.5, 0.3], [0.5, -0.4, 0.3]),
    ([0.5, 0.0, 0.7], [0.5, 0.0, 0.6]),
])
def test_workspace_box(p, expect):
    prev = sp(expect)  # start next to the wall so no step limit gets in the way
    c = clip_target(prev, sp(p), None, LIM)
    assert c.kinds == ["workspace"]
    assert np.allclose(c.setpoint.p, expect)


def test_table_floor_is_its_own_limit():
    prev = sp([0.5, 0.0, 0.07])
    c = clip_target(prev, sp([0.5, 0.0, 0.03]), None, LIM)  # above the box floor, below the table + clearance
    assert c.kinds == ["floor"] and c.setpoint.p[2] == pytest.approx(0.06)
    c = clip_target(prev, sp([0.5, 0.0, -0.2]), None, LIM)  # below the box as well
    assert c.kinds == ["workspace", "floor"] and c.setpoint.p[2] == pytest.approx(0.06)


def test_step_translation_moves_a_bounded_amount_towards_the_request():
    c = clip_target(HOME, sp([0.7, 0.0, 0.3]), None, LIM)
    assert c.kinds == ["step_translation"]
    assert np.allclose(c.setpoint.p, [0.55, 0.0, 0.3])


def test_step_rotation():
    want = rotvec_to_quat([0.0, 0.0, 1.0])
    start = sp([0.5, 0.0, 0.3], [0, 0, 0, 1])
    c = clip_target(start, sp([0.5, 0.0, 0.3], want), None, LIM)
    assert c.kinds == ["step_rotation"]
    assert float(quat_angle(c.setpoint.q, [0, 0, 0, 1])) == pytest.approx(0.3)
    # on the way towards the request: the remaining angle shrank by exactly the step
    assert float(quat_angle(c.setpoint.q, want)) == pytest.approx(0.7)


def test_speed_translation_and_rotation_use_the_target_times():
    # 4 cm in 0.1 s is within the 5 cm step but 0.4 m/s > 0.25 m/s
    c = clip_target(HOME, sp([0.54, 0.0, 0.3]), 0.1, LIM)
    assert c.kinds == ["speed_translation"]
    assert np.allclose(c.setpoint.p, [0.525, 0.0, 0.3])
    start = sp([0.5, 0.0, 0.3], [0, 0, 0, 1])
    c = clip_target(start, sp([0.5, 0.0, 0.3], rotvec_to_quat([0.2, 0.0, 0.0])), 0.1, LIM)
    assert c.kinds == ["speed_rotation"]
    assert float(quat_angle(c.setpoint.q, [0, 0, 0, 1])) == pytest.approx(0.1)
    # a target due at (or before) the previous one's time cannot move at all
    c = clip_target(HOME, sp([0.51, 0.0, 0.3]), 0.0, LIM)
    assert np.allclose(c.setpoint.p, HOME.p)


@pytest.mark.parametrize("g,expect", [(0.2, 0.09), (-0.01, 0.0)])
def test_gripper_range(g, expect):
    c = clip_target(HOME, sp(HOME.p, g=g), 0.1, LIM)
    assert c.kinds == ["gripper"] and c.setpoint.g == expect


def test_outside_the_box_moves_towards_it_without_jumping():
    parked = sp([0.5, 0.0, 0.9])  # arm parked above the workspace
    c = clip_target(parked, sp([0.5, 0.0, 0.9]), None, LIM)
    assert "workspace" in c.kinds and "step_translation" in c.kinds
    assert np.allclose(c.setpoint.p, [0.5, 0.0, 0.85])


def test_rate_limit_per_cycle():
    c = rate_limit(HOME, sp([0.6, 0.0, 0.3]), 0.01, LIM)  # 10 ms at 0.25 m/s (5 % slack)
    assert c.kinds == ["speed_translation"]
    assert c.setpoint.p[0] == pytest.approx(0.5 + 0.25 * 0.01 * 1.05)
    c = rate_limit(HOME, sp([0.5024, 0.0, 0.3]), 0.01, LIM)  # within the limit: untouched
    assert c.kinds == [] and c.setpoint.p[0] == pytest.approx(0.5024)
    c = rate_limit(sp([0.5, 0.0, 0.06]), sp([0.5, 0.0, 0.0]), 1.0, LIM)
    assert "floor" in c.kinds and c.setpoint.p[2] == pytest.approx(0.06)


@pytest.mark.parametrize("times,deadline,reason", [
    ([100, 200], -1, "stale"),
    ([100, 200], 0, "stale"),
    ([100, 200], int(3e9), "deadline_too_far"),
    ([200, 100], 500, "targets_not_increasing"),
    ([100, 100], 500, "targets_not_increasing"),
    ([100, int(2.5e9)], 500, "target_too_far"),
    ([-200, -100], 500, "targets_in_past"),
    (list(range(1, 66)), 500, "too_many_targets"),
    ([100, 200], 500, None),
    ([], 500, None),
])
def test_command_time_sanity(times, deadline, reason):
    assert check_command_times(times, 0, deadline, LIM) == reason


@pytest.mark.parametrize("kw,match", [
    ({"workspace_min": (0.5, 0, 0), "workspace_max": (0.4, 1, 1)}, "below workspace_max"),
    ({"table_z_m": 0.7}, "floor"),
    ({"max_speed_m_s": 0.0}, "max_speed_m_s"),
    ({"max_step_rad": 4.0}, "max_step_rad"),
    ({"gripper_min_m": 0.1, "gripper_max_m": 0.05}, "gripper range"),
])
def test_bad_limits_are_refused(kw, match):
    with pytest.raises(SafetyConfigError, match=match):
        SafetyLimits(**kw).validate()
