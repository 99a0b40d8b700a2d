"""The simulated grasp holds on the finger pads' squeeze tolerance (``WorldConfig.grasp_squeeze_m``):
fingers commanded to the saturated width a real encoder reads while holding (a little above the
object's size) grip the cube; fingers that stop further out than the tolerance do not; opening past the
release margin lets go."""

from __future__ import annotations

import pytest

from egoguide.sim import World, WorldConfig
from egoguide.sim.world import MAX_WIDTH, extent_along, grasp_psi, pose, tool_rotation


def _fingers_around_the_cube(cfg: WorldConfig | None = None) -> tuple[World, float]:
    w = World("pick_cube", seed=3, mode="robot", config=cfg)
    cube = w.body(w.task.subgoals[0].obj)
    R = tool_rotation(grasp_psi(cube, w.tool), 0.0)
    w.reset(3, tool_pose=pose(R, cube.pose[:3, 3].copy()), gripper_width=MAX_WIDTH * 0.8)
    cube = w.body(w.task.subgoals[0].obj)
    return w, extent_along(cube.spec, cube.pose[:3, :3], R[:, 0])


def _close(w: World, width: float, seconds: float = 1.0) -> None:
    for _ in range(int(seconds / 0.01)):
        w.step(w.tool.copy(), width, 0.01)


@pytest.mark.parametrize("over_mm", [0.0, 0.2, 1.6, 2.9])
def test_fingers_at_the_saturated_width_grip(over_mm):
    w, size = _fingers_around_the_cube()
    _close(w, size + over_mm / 1000)
    assert w.held is not None, f"no grip with the fingers {over_mm} mm over the cube's {size * 1000:.1f} mm"
    assert w.width >= size - 1e-9  # never inside the object
    z0 = w.held.pose[2, 3]
    lifted = w.tool.copy()
    lifted[2, 3] += 0.05
    for _ in range(100):
        w.step(lifted, size + over_mm / 1000, 0.01)
    assert w.held is not None and w.held.pose[2, 3] > z0 + 0.04  # it comes up with the tool


def test_fingers_short_of_the_tolerance_do_not_grip():
    cfg = WorldConfig()
    w, size = _fingers_around_the_cube(cfg)
    _close(w, size + cfg.grasp_squeeze_m + 0.002)
    assert w.held is None


def test_without_the_tolerance_the_saturated_width_would_not_grip():
    """What the tolerance is for: the same labels on rigid fingers (tolerance 0) never grasp."""
    w, size = _fingers_around_the_cube(WorldConfig(grasp_squeeze_m=0.0))
    _close(w, size + 0.0016)
    assert w.held is None


def test_opening_past_the_release_margin_lets_go():
    cfg = WorldConfig()
    w, size = _fingers_around_the_cube(cfg)
    _close(w, size + 0.001)
    assert w.held is not None
    _close(w, size + cfg.release_margin_m - 0.001, 0.3)  # loosening within the margin keeps it
    assert w.held is not None
    _close(w, size + cfg.release_margin_m + 0.002, 0.3)
    assert w.held is None
