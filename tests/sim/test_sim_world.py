"""The simulated world: layouts, kinematic grasping, the subgoal detectors, termination, the robot arm,
the occluder and the head."""

from __future__ import annotations

import math

import numpy as np
import pytest

from egoguide.common.geometry import matrix_to_quat, quat_angle
from egoguide.sim import TASKS, World
from egoguide.sim.tasks import layout_ok
from egoguide.sim.world import (
    MAX_WIDTH,
    T_TOOL_WRISTCAM,
    WORK_AREA,
    WorldConfig,
    grasp_psi,
    pose,
    tool_rotation,
)


def move(w: World, T: np.ndarray, width: float, seconds: float, dt: float = 0.05):
    for _ in range(int(round(seconds / dt))):
        st = w.step(T, width, dt)
    return st


def above(w: World, name: str, dz: float, psi: float | None = None, tilt: float = 0.0) -> np.ndarray:
    b = w.body(name)
    R = tool_rotation(grasp_psi(b, w.tool) if psi is None else psi, tilt)
    return pose(R, b.pose[:3, 3] + [0, 0, dz])


def pick(w: World, name: str, psi: float | None = None) -> None:
    move(w, above(w, name, 0.08, psi), MAX_WIDTH, 0.6)
    T = above(w, name, 0.0, psi)
    move(w, T, MAX_WIDTH, 0.3)
    move(w, T, 0.0, 0.5)
    T[2, 3] += 0.12
    move(w, T, 0.0, 0.6)


def place(w: World, container: str) -> None:
    c = w.body(container)
    T = w.tool.copy()
    T[:2, 3] = c.pose[:2, 3]
    T[2, 3] = 0.12
    move(w, T, 0.0, 0.6)
    T[2, 3] = 0.07
    move(w, T, 0.0, 0.4)
    move(w, T, MAX_WIDTH, 0.6)


@pytest.mark.parametrize("task", list(TASKS))
def test_layouts_are_reproducible_and_within_the_appendix_ranges(task):
    spec = TASKS[task]
    x0, x1, y0, y1 = spec.region
    layouts = [World(task, seed=s).layout for s in range(30)]
    assert World(task, seed=3).layout == layouts[3]  # a seed reproduces a layout exactly
    assert len({tuple(sorted(lay.items())) for lay in layouts}) == 30
    for lay in layouts:
        assert layout_ok(spec, lay)
        for o in spec.objects:
            x, y, yaw = lay[o.name]
            assert x0 <= x <= x1 and y0 <= y <= y1
            lo, hi = o.yaw_range
            assert lo <= yaw <= hi
    # The ranges are used, not just a corner of them.
    xs = np.array([lay[spec.objects[0].name][0] for lay in layouts])
    assert xs.max() - xs.min() > 0.5 * (x1 - x0)
    if task == "pick_cube":
        yaws = np.degrees([lay["cube"][2] for lay in layouts])
        assert yaws.min() >= -45 and yaws.max() <= 45 and yaws.max() - yaws.min() > 45


def test_pick_and_place_cube_progress_and_success():
    w = World("pick_cube", seed=1)
    assert w.progress() == 0.0 and not w.success()
    pick(w, "cube")
    assert w.held is w.body("cube")
    assert w.progress() == 0.5 and not w.success()
    # Holding it, the fingers stop at the cube's width and the cube follows the tool rigidly.
    assert abs(w.width - 0.04) < 1e-6
    rel = np.linalg.inv(w.tool) @ w.body("cube").pose
    move(w, w.tool @ pose(np.eye(3), np.array([0.02, -0.01, 0.0])), 0.0, 0.3)
    assert np.allclose(np.linalg.inv(w.tool) @ w.body("cube").pose, rel)
    place(w, "box")
    st = w.state()
    assert w.held is None and st.progress == 1.0 and st.success and st.termination == "success"
    assert w.in_container("cube", "box")


def test_a_misaligned_grasp_slips():
    w = World("pick_cube", seed=1)
    b = w.body("cube")
    yaw = math.atan2(b.pose[1, 0], b.pose[0, 0])
    pick(w, "cube", psi=yaw + math.radians(45))  # closing on the cube's edges
    assert w.held is None and w.progress() == 0.0
    assert w.width == 0.0  # the fingers closed through nothing


def test_closing_beside_the_object_catches_nothing():
    w = World("pick_cube", seed=1)
    T = above(w, "cube", 0.0)
    T[:3, 3] += T[:3, 1] * 0.03  # 3 cm off along the finger depth
    move(w, T, MAX_WIDTH, 0.4)
    move(w, T, 0.0, 0.5)
    assert w.held is None


def test_dropping_outside_keeps_the_latched_pick_but_no_success():
    w = World("pick_cube", seed=2)
    pick(w, "cube")
    T = w.tool.copy()
    box = w.body("box").pose[:3, 3]
    T[:2, 3] = box[:2] + np.array([0.0, 0.12 if box[1] < 0 else -0.12])
    move(w, T, 0.0, 0.5)
    move(w, T, MAX_WIDTH, 1.0)
    cube = w.body("cube")
    assert not cube.falling and abs(cube.pose[2, 3] - 0.02) < 1e-9  # resting on the table
    assert w.progress() == 0.5 and not w.success() and w.termination() is None


def test_sort_must_be_done_in_order():
    w = World("sort", seed=3)
    pick(w, "chili")
    place(w, "red_tray")
    assert w.in_container("chili", "red_tray")
    assert w.progress() == 0.0  # chili first does not count
    pick(w, "green_pepper")
    assert w.progress() == 0.25
    place(w, "green_tray")
    assert w.progress() == 0.5
    # The chili is already in its tray, but "pick the chili" (75 %) has not happened yet.
    pick(w, "chili")
    assert w.progress() == 0.75
    place(w, "red_tray")
    assert w.progress() == 1.0 and w.success()


def test_an_object_off_the_table_is_lost():
    w = World("pick_cube", seed=4)
    pick(w, "cube")
    T = w.tool.copy()
    T[:3, 3] = [0.5, 0.75, 0.15]  # beyond the table's edge (y = 0.6)
    move(w, T, 0.0, 1.0)
    move(w, T, MAX_WIDTH, 1.0)
    assert w.body("cube").lost and w.termination() == "object_lost"


def test_leaving_the_working_area_for_five_seconds_ends_the_trial():
    w = World("pick_cube", seed=4)
    T = w.tool.copy()
    T[2, 3] = WORK_AREA[2][1] + 0.1
    move(w, T, 0.05, 4.9)
    assert w.termination() is None
    T2 = w.tool.copy()
    T2[2, 3] = 0.2
    move(w, T2, 0.05, 0.5)  # back inside: the clock restarts
    move(w, T, 0.05, 4.0)
    assert w.termination() is None
    move(w, T, 0.05, 1.2)
    assert w.termination() == "out_of_workspace"


def test_the_tool_does_not_go_through_the_table():
    w = World("pick_cube", seed=0)
    T = w.tool.copy()
    T[2, 3] = -0.05
    st = w.step(T, 0.05, 0.05)
    assert st.tool_pose[2, 3] > 0


def test_robot_arm_follows_under_velocity_limits():
    cfg = WorldConfig(robot_max_linear=0.4, robot_max_angular=1.0)
    w = World("pick_cube", seed=0, mode="robot", config=cfg)
    T = pose(tool_rotation(math.pi / 2 + 1.2, 0.0), w.tool[:3, 3] + [0.2, 0.15, -0.1])
    dt = 0.02
    prev = w.tool.copy()
    for _ in range(20):
        st = w.step(T, 0.08, dt)
        assert st.clipped
        dp = np.linalg.norm(st.tool_pose[:3, 3] - prev[:3, 3])
        da = quat_angle(matrix_to_quat(st.tool_pose[:3, :3]), matrix_to_quat(prev[:3, :3]))
        assert dp <= 0.4 * dt + 1e-9 and da <= 1.0 * dt + 1e-9
        prev = st.tool_pose
    for _ in range(100):
        st = w.step(T, 0.08, dt)
    assert np.allclose(st.tool_pose, T, atol=1e-9) and not st.clipped
    # The robot's head camera is the fixed egocentric camera, about 70 cm above the table.
    assert np.allclose(w.camera_pose("head"), w.camera_pose("ego"))
    assert abs(w.camera_pose("ego")[2, 3] - 0.70) < 0.01
    # Reach is limited too.
    far = T.copy()
    far[:3, 3] = [2.0, 0.0, 0.2]
    for _ in range(200):
        st = w.step(far, 0.08, dt)
    assert st.tool_pose[0, 3] <= 0.92 + 1e-9 and st.clipped


def test_poses_share_one_world_frame():
    w = World("pick_cube", seed=0)
    obs = w.observe(size=32)
    assert set(obs) >= {"wrist_pose", "head_pose", "gripper_width", "wrist_image", "head_image", "task"}
    assert np.allclose(w.camera_pose("wrist"), obs["wrist_pose"] @ T_TOOL_WRISTCAM)
    # The head looks at the table region from the demonstrator's side: the workspace centre is in view.
    uv, ok = w.camera_model("head").project_world(np.array([0.45, 0.0, 0.0]), obs["head_pose"])
    assert ok and w.camera_model("head").in_image(uv)
    assert obs["wrist_image"].shape == (32, 32, 3)


def test_head_sways_a_little_and_turns_to_look_at_the_work():
    w = World("pick_cube", seed=5)
    T = w.tool.copy()
    pos = []
    for _ in range(200):  # 10 s holding still
        w.step(T, 0.05, 0.05)
        pos.append(w.head_pose()[:3, 3])
    pos = np.array(pos)
    spread = pos.std(axis=0).max()
    assert 0.001 < spread < 0.03  # it moves (unintentionally), by millimetres to a few centimetres
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert steps.max() < 0.01  # smoothly
    target = w.body("box").pose[:3, 3]
    w.set_gaze(target)
    for _ in range(30):
        w.step(T, 0.05, 0.05)
    H = w.head_pose()
    d = (target - H[:3, 3]) / np.linalg.norm(target - H[:3, 3])
    assert math.degrees(math.acos(float(d @ H[:3, 2]))) < 12.0


def test_occluder_hides_the_target_from_the_wrist_but_not_the_ego_camera():
    w = World("occluded", seed=6)
    T = above(w, "cube", 0.15)
    hidden, visible, phases = [], [], []
    for _ in range(120):  # 6 s = two occlusion periods
        w.step(T, 0.07, 0.05)
        wf = w.render_frame("wrist", 64)
        ef = w.render_frame("ego", 96)
        cube = w.label_of("cube")
        phases.append(w.occluding())
        (hidden if w.occluding() else visible).append(((wf.labels == cube).sum(), (ef.labels == cube).sum()))
    frac = np.mean(phases)
    assert 0.35 < frac < 0.65  # regularly: about half of the time
    assert any(a != b for a, b in zip(phases, phases[1:], strict=False))
    assert all(wrist == 0 for wrist, _ in hidden)  # the wrist camera loses the cube
    assert all(ego > 0 for _, ego in hidden)  # the egocentric camera still sees it
    assert all(wrist > 0 for wrist, _ in visible)
    assert World("pick_cube", seed=6).occluding() is False


def test_snapshot_restore_and_determinism():
    a = World("sort", seed=9)
    b = World("sort", seed=9)
    T = above(a, "green_pepper", 0.1)
    for _ in range(10):
        sa, sb = a.step(T, 0.08, 0.05), b.step(T, 0.08, 0.05)
    assert np.array_equal(sa.head_pose, sb.head_pose)
    snap = a.snapshot()
    img = a.render("head", 48)
    for _ in range(10):
        a.step(T, 0.0, 0.05)
    assert not np.array_equal(a.render("head", 48), img)
    a.restore(snap)
    assert np.array_equal(a.render("head", 48), img)


def test_partial_starts_are_mid_task():
    for task, spec in TASKS.items():
        for k in range(1, spec.n_subgoals):
            w = World(task, seed=k, mode="hand")
            st = w.reset(seed=20 + k, start_stage=k)
            assert w.partial and st.stage >= k and st.progress == pytest.approx(k / spec.n_subgoals)
            last = spec.subgoals[k - 1]
            if last.kind == "pick":
                assert st.held == last.obj
            else:
                assert st.held is None and w.in_container(last.obj, last.container)


def test_bad_step_arguments_are_refused():
    w = World("pick_cube", seed=0)
    with pytest.raises(ValueError):
        w.step(np.full((4, 4), np.nan), 0.05, 0.05)
    with pytest.raises(ValueError):
        w.step(np.eye(3), 0.05, 0.05)
    with pytest.raises(ValueError):
        w.step(w.tool, 0.05, 0.0)
    with pytest.raises(ValueError):
        w.step(w.tool, float("nan"), 0.05)
    with pytest.raises(ValueError):
        World("juggle")
    st = w.step(w.tool, 5.0, 0.05)  # a width beyond the gripper's range is clipped, not an error
    assert st.gripper_width <= MAX_WIDTH


def test_a_given_layout_is_used_and_checked():
    lay = {"cube": (0.40, 0.05, 0.1), "box": (0.52, -0.08, 0.0)}
    w = World("pick_cube", seed=0)
    w.reset(1, layout=lay)
    assert np.allclose(w.body("cube").pose[:2, 3], [0.40, 0.05]) and w.layout == lay
    with pytest.raises(ValueError, match="missing"):
        w.reset(1, layout={"cube": (0.4, 0.0, 0.0)})
