"""The simulated tabletop world: objects, a kinematic gripper, a person's head or a robot arm, and
cameras rendered through the project's camera models.

Two modes share everything except who moves the tool and where the head camera is:
- ``mode="hand"``: the demonstrator's hand holds the gripper (the tool goes exactly where it is told,
  except through the table), and the head camera ``head`` moves as a person's head does: small
  unintentional sway plus turning to look at the work (``set_gaze``).
- ``mode="robot"``: a kinematic Cartesian arm follows target tool poses under linear and angular
  velocity limits inside a reachable box, and ``head`` is the fixed egocentric camera (the appendix:
  about 70 cm above the table, close to the demonstrator's viewing direction; three placements).

Frames (see tasks.py for the world frame): the tool frame T^W has its origin at the tool centre point
between the fingertips, z along the approach direction (out of the gripper), x along the fingers'
closing direction. Camera poses use OpenCV's optical frame (x right, y down, z forward). ``wrist`` is
a fisheye camera fixed to the gripper, ``head`` the head camera T^H (pinhole), ``ego`` the fixed
egocentric camera. All poses are 4×4 matrices in the one world frame.

Grasping is kinematic: when the fingers close on a graspable object that lies between them (within
tolerances of position and of alignment with the closing direction), it attaches to the tool and
follows it; opening releases it and it drops onto whatever is below (a container's floor, its rim,
the table, or off the table onto the floor, where it is lost).

The finger pads are compliant (``WorldConfig.grasp_squeeze_m``, 3 mm: soft pads of about 1.5 mm
compliance each, as UMI-style TPU fingers and rubber-padded parallel grippers have): a grip holds once
the fingers are closed to within that much of the object's size, not only at or below it. This is what
a real rig can reproduce: an encoder on a gripper holding a 40 mm cube reads the saturated width, a
little above 40 mm (the recorded labels hold 40.2–41.6 mm), so a policy that copies its labels commands
that width, never less; a grasp that demanded the fingers at or below the object's size could only be
reached by commands no demonstration contains. Opening lets go past ``release_margin_m`` (4 mm) above
the object's size, so a grip taken within the squeeze tolerance is not released by the same command.
The tolerance is a property of the gripper, the same for every method and every data set.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from egoguide.common.camera_model import CameraModel, FisheyeCamera, PinholeCamera, _cross3, look_at
from egoguide.common.geometry import matrix_to_quat, quat_to_matrix, slerp
from egoguide.sim.render import BOX as R_BOX
from egoguide.sim.render import CYLINDER as R_CYLINDER
from egoguide.sim.render import HOLLOW as R_HOLLOW
from egoguide.sim.render import Frame, Renderer, Scene, TableSpec
from egoguide.sim.tasks import (
    CONTAINER,
    CUBE,
    CYLINDER,
    Layout,
    ObjectSpec,
    TaskSpec,
    get_task,
    sample_layout,
)

# Gripper geometry in the tool frame (metres).
MAX_WIDTH = 0.085
FINGER_HALF = np.array([0.006, 0.011, 0.030])
FINGER_Z = -0.020  # finger centre: pads span z in [-0.05, 0.01]
PALM_HALF = np.array([0.052, 0.012, 0.012])
PALM_Z = -0.062
T_TOOL_WRISTCAM = np.array([[1.0, 0, 0, 0], [0, 1, 0, -0.05], [0, 0, 1, -0.072], [0, 0, 0, 1]])
GRASP_Y_TOL = FINGER_HALF[1] + 0.006
GRASP_Z_RANGE = (-0.045, 0.014)
GRASP_ALIGN_DEG = 20.0
GRAVITY = 9.81

# The table and the regular working area (appendix: a trial ends when the end effector leaves it
# for 5 s).
TABLE = TableSpec()
WORK_AREA = ((0.12, 0.88), (-0.45, 0.45), (-0.01, 0.45))
ROBOT_REACH = ((0.10, 0.92), (-0.50, 0.50), (0.008, 0.60))
MIN_TCP_Z = 0.008  # the fingertips (1 cm past the TCP along z) touch the table about here

# The fixed egocentric camera: about 70 cm above the table, from the demonstrator's side (appendix).
EGO_SETTINGS: dict[int, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    1: ((-0.10, 0.00, 0.70), (0.45, 0.0, 0.0)),
    2: ((-0.05, 0.30, 0.70), (0.45, 0.0, 0.0)),
    3: ((0.00, -0.35, 0.62), (0.47, 0.05, 0.0)),
}
HEAD_STANCE = np.array([-0.06, 0.04, 0.56])  # a standing person's eyes, metres in the world frame
HAND_HOME = np.array([0.24, -0.10, 0.20])
ROBOT_HOME = np.array([0.30, 0.0, 0.25])


def default_wrist_camera() -> FisheyeCamera:
    """A UMI-like wide fisheye (≈ 135° across the image width) at a native 480×480."""
    K = np.array([[200.0, 0.0, 239.5], [0.0, 200.0, 239.5], [0.0, 0.0, 1.0]])
    return FisheyeCamera(K, np.array([0.03, -0.01, 0.002, 0.0]), 480, 480)


def default_head_camera() -> PinholeCamera:
    """A headset passthrough-like pinhole camera (≈ 72° horizontal field of view) with mild barrel."""
    f = 240.0 / math.tan(math.radians(36.0))
    K = np.array([[f, 0.0, 239.5], [0.0, f, 239.5], [0.0, 0.0, 1.0]])
    return PinholeCamera(K, np.array([-0.04, 0.006, 0.0, 0.0, 0.0]), 480, 480)


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def tool_rotation(psi: float, tilt: float) -> np.ndarray:
    """Tool orientation whose fingers close along the horizontal direction at angle ``psi`` (world
    yaw) and whose approach axis points down, tilted by ``tilt`` away from the demonstrator (psi = 90°
    is the comfortable grasp of a person standing at -x: fingers closing left-right)."""
    x = np.array([math.cos(psi), math.sin(psi), 0.0])
    h = np.array([math.sin(psi), -math.cos(psi), 0.0])
    z = math.cos(tilt) * np.array([0.0, 0.0, -1.0]) + math.sin(tilt) * h
    y = _cross3(z, x)
    return np.stack([x, y, z], axis=1)


def tool_angles(R: np.ndarray) -> tuple[float, float]:
    """(psi, tilt) of a tool rotation (inverse of ``tool_rotation`` for rotations of that family)."""
    x = R[:, 0]
    psi = math.atan2(x[1], x[0])
    z = R[:, 2]
    h = np.array([math.sin(psi), -math.cos(psi), 0.0])
    tilt = math.atan2(float(z @ h), float(-z[2]))
    return psi, tilt


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    v = _cross3(a, b)
    c = float(a @ b)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        p = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        k = _cross3(a, p)
        k /= np.linalg.norm(k)
        return 2 * np.outer(k, k) - np.eye(3)
    k = v / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * Kx + (1 - math.cos(ang)) * (Kx @ Kx)


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    u, _s, vt = np.linalg.svd(R)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def extent_along(spec: ObjectSpec, R_obj: np.ndarray, u: np.ndarray) -> float:
    """Width of the object measured along world direction u (unit)."""
    v = R_obj.T @ u
    if spec.shape == CYLINDER:
        hl, r = spec.half[0], spec.half[1]
        c = min(1.0, abs(float(v[0])))
        return 2 * (hl * c + r * math.sqrt(max(0.0, 1 - c * c)))
    return 2 * float(np.abs(v) @ np.asarray(spec.half))


def vertical_extent(spec: ObjectSpec, R_obj: np.ndarray) -> float:
    return extent_along(spec, R_obj, np.array([0.0, 0.0, 1.0])) / 2


@dataclass
class Body:
    spec: ObjectSpec
    pose: np.ndarray
    label: int
    held: bool = False
    falling: bool = False
    lost: bool = False
    vz: float = 0.0
    grasp: np.ndarray | None = None  # T_tool_obj while held
    grip_extent: float = 0.0


@dataclass
class WorldConfig:
    wrist_camera: CameraModel = field(default_factory=default_wrist_camera)
    head_camera: CameraModel = field(default_factory=default_head_camera)
    ego_camera: CameraModel = field(default_factory=default_head_camera)
    ego_setting: int = 1
    T_world_ego: np.ndarray | None = None  # overrides ego_setting
    gripper_speed_hand: float = 0.30  # m/s, a hand squeezing the handle
    gripper_speed_robot: float = 0.10  # m/s
    robot_max_linear: float = 0.50  # m/s
    robot_max_angular: float = 2.0  # rad/s
    occlusion_period_s: float = 3.0
    occlusion_duty: float = 0.5
    out_of_area_s: float = 5.0
    # The finger pads' compliance: a grip holds once the fingers are within this of the object's size
    # (module docstring); opening beyond release_margin_m above the size lets go.
    grasp_squeeze_m: float = 0.003
    release_margin_m: float = 0.004
    head_sway_m: float = 0.008
    head_jitter_deg: float = 0.8


class HeadModel:
    """A person's head: a stance (viewpoint), slow postural sway, a lean towards the working hand, a
    look point that follows the gaze target with a lag, and small angular jitter."""

    def __init__(self, rng: np.random.Generator, sway: float = 0.008, jitter_deg: float = 0.8) -> None:
        self.rng = rng
        self.sway_sigma = sway
        self.jitter_sigma = math.radians(jitter_deg)
        self.stance = HEAD_STANCE.copy()
        self.sway = np.zeros(3)
        self.lean = np.zeros(3)
        self.ang = np.zeros(3)  # yaw, pitch, roll jitter
        self.look = np.array([0.45, 0.0, 0.0])

    def reset(self, stance: np.ndarray, look: np.ndarray) -> None:
        self.stance = np.asarray(stance, dtype=float).copy()
        self.sway = self.rng.normal(0, self.sway_sigma * 0.5, 3)
        self.lean = np.zeros(3)
        self.ang = self.rng.normal(0, self.jitter_sigma * 0.5, 3)
        self.look = np.asarray(look, dtype=float).copy()

    def step(self, dt: float, gaze: np.ndarray, hand: np.ndarray) -> None:
        # Ornstein-Uhlenbeck sway (τ = 1.5 s) and angular jitter (τ = 0.7 s): unintentional motion.
        for state, sigma, tau in ((self.sway, self.sway_sigma, 1.5), (self.ang, self.jitter_sigma, 0.7)):
            a = math.exp(-dt / tau)
            state *= a
            state += self.rng.normal(0, sigma * math.sqrt(1 - a * a), 3)
        # Leaning towards the hand (slow) and turning to look at the work (faster, lagging the gaze).
        target_lean = np.array([0.12 * (hand[0] - 0.35), 0.22 * (hand[1] - self.stance[1]), 0.0])
        self.lean += (target_lean - self.lean) * (1 - math.exp(-dt / 1.0))
        want = 0.85 * np.asarray(gaze, dtype=float) + 0.15 * np.asarray(hand, dtype=float)
        self.look += (want - self.look) * (1 - math.exp(-dt / 0.3))

    def pose(self) -> np.ndarray:
        pos = self.stance + self.sway + self.lean
        T = look_at(pos, self.look)
        yaw, pitch, roll = self.ang
        # Jitter about the camera's own axes: roll about z (optical axis), pitch about x, yaw about y.
        cz, sz = math.cos(roll), math.sin(roll)
        cx, sx = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])
        Rx = np.array([[1.0, 0, 0], [0, cx, -sx], [0, sx, cx]])
        Ry = np.array([[cy, 0, sy], [0, 1.0, 0], [-sy, 0, cy]])
        T[:3, :3] = T[:3, :3] @ Ry @ Rx @ Rz
        return T


@dataclass
class WorldState:
    """What ``reset`` and ``step`` return (copies; safe to keep)."""

    t: float
    tool_pose: np.ndarray  # T^W (4×4)
    gripper_width: float
    head_pose: np.ndarray  # T^H (4×4)
    objects: dict[str, np.ndarray]  # name -> 4×4 pose
    held: str | None
    stage: int  # subgoals achieved, in order
    progress: float  # task progress score, 0..1
    success: bool
    termination: str | None  # None, "success", "out_of_workspace", "object_lost"
    clipped: bool = False  # robot mode: the target was limited (velocity or reach) this step


class World:
    """``World(task, seed)``; ``reset(seed)``; ``step(target_tool_pose, gripper_width, dt)``;
    ``render(camera, size)``; ``observe()``; ``progress()``; ``success()``; ``termination()``."""

    CAMERAS = ("wrist", "head", "ego")

    def __init__(self, task: str | TaskSpec = "pick_cube", seed: int = 0, mode: str = "hand",
                 config: WorldConfig | None = None) -> None:
        self.task = get_task(task) if isinstance(task, str) else task
        if mode not in ("hand", "robot"):
            raise ValueError("mode must be 'hand' or 'robot'")
        self.mode = mode
        self.config = config or WorldConfig()
        c = self.config
        if c.T_world_ego is not None:
            self.T_world_ego = np.asarray(c.T_world_ego, dtype=float)
        else:
            if c.ego_setting not in EGO_SETTINGS:
                raise ValueError(f"ego_setting must be one of {sorted(EGO_SETTINGS)}")
            eye, tgt = EGO_SETTINGS[c.ego_setting]
            self.T_world_ego = look_at(np.array(eye), np.array(tgt))
        self._models = {"wrist": c.wrist_camera, "head": c.head_camera if mode == "hand" else c.ego_camera,
                        "ego": c.ego_camera}
        self._renderers: dict[tuple[str, int, int], Renderer] = {}
        self.reset(seed)

    # Setup -------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, *, layout: Layout | None = None,
              tool_pose: np.ndarray | None = None, gripper_width: float | None = None,
              head_stance: np.ndarray | None = None, start_stage: int = 0) -> WorldState:
        """Start a new episode. ``seed`` draws the layout (within the appendix's ranges), the head's
        motion and the occluder's phase; ``layout``/``tool_pose``/``head_stance`` override parts of it
        (the demonstrators use this to set up a chosen start); ``start_stage`` > 0 starts mid-task
        with that many subgoals already done (a partial demonstration)."""
        if seed is None:
            seed = getattr(self, "seed", 0) + 1
        self.seed = int(seed)
        ss = np.random.SeedSequence(self.seed)
        r_layout, r_head, r_occ, r_partial = (np.random.default_rng(s) for s in ss.spawn(4))
        self.rng = r_partial
        if layout is not None:
            missing = [o.name for o in self.task.objects if o.name not in layout]
            bad = [k for k, v in layout.items() if len(v) != 3 or not all(math.isfinite(float(x)) for x in v)]
            if missing or bad:
                raise ValueError(f"layout for {self.task.name}: missing {missing}, malformed {bad}")
        self.layout = dict(layout) if layout is not None else sample_layout(self.task, r_layout)
        self.t = 0.0
        self.bodies: list[Body] = []
        for i, spec in enumerate(self.task.objects):
            x, y, yaw = self.layout[spec.name]
            self.bodies.append(Body(spec, pose(rot_z(yaw), np.array([x, y, spec.rest_height])), label=i + 1))
        self._by_name = {b.spec.name: b for b in self.bodies}
        if not 0 <= start_stage < self.task.n_subgoals:
            raise ValueError(f"start_stage must be in 0..{self.task.n_subgoals - 1}")
        home = HAND_HOME if self.mode == "hand" else ROBOT_HOME
        self.tool = pose(tool_rotation(math.pi / 2, math.radians(25) if self.mode == "hand" else 0.0), home)
        self.width = MAX_WIDTH * 0.6
        self.stage = 0
        self.partial = start_stage > 0
        if start_stage:
            self._setup_partial(start_stage)
        if tool_pose is not None:
            self.tool = self._check_pose(tool_pose)
        if gripper_width is not None:
            self.width = float(np.clip(gripper_width, 0.0, MAX_WIDTH))
        self._follow_held()
        self.start_stage = start_stage
        self.stage = max(self.stage, start_stage)
        self.gaze = self.tool[:3, 3].copy()
        self.head = HeadModel(r_head, self.config.head_sway_m, self.config.head_jitter_deg)
        stance = HEAD_STANCE if head_stance is None else np.asarray(head_stance, dtype=float)
        self.head.reset(stance, np.array([self.task.region_center[0], self.task.region_center[1], 0.0]))
        self.occ_phase = float(r_occ.uniform(0, 1))
        self.occluder: tuple[np.ndarray, np.ndarray] | None = None
        self._update_occluder()
        self.out_of_area = 0.0
        self._termination: str | None = None
        self.clipped_steps = 0
        self._last_clipped = False
        self._scene: Scene | None = None
        self._version = getattr(self, "_version", 0) + 1
        self._head_cache: tuple[int, np.ndarray] | None = None
        self._update_progress()
        return self.state()

    def _setup_partial(self, k: int) -> None:
        """Arrange the objects as if the first k subgoals were done (and the k-th just happened)."""
        rng = self.rng
        subs = self.task.subgoals
        last_place: str | None = None
        for i in range(k):
            sg = subs[i]
            if sg.kind == "place":
                b, c = self._by_name[sg.obj], self._by_name[sg.container]
                ix = c.spec.half[0] - c.spec.wall
                iy = c.spec.half[1] - c.spec.wall
                # A resting spot inside the container with the object aligned with it (so it fits).
                fx = extent_along(b.spec, rot_z(0), np.array([1.0, 0, 0])) / 2
                fy = extent_along(b.spec, rot_z(0), np.array([0, 1.0, 0])) / 2
                lx = rng.uniform(-max(0.0, ix - fx) * 0.6, max(0.0, ix - fx) * 0.6)
                ly = rng.uniform(-max(0.0, iy - fy) * 0.6, max(0.0, iy - fy) * 0.6)
                cyaw = math.atan2(c.pose[1, 0], c.pose[0, 0])
                yaw = cyaw + rng.normal(0, math.radians(8))
                p = c.pose[:3, :3] @ np.array([lx, ly, 0.0]) + c.pose[:3, 3]
                p[2] = c.pose[2, 3] - c.spec.half[2] + c.spec.wall + b.spec.rest_height
                b.pose = pose(rot_z(yaw), p)
                last_place = sg.container
        sg = subs[k - 1]
        if sg.kind == "pick":
            b = self._by_name[sg.obj]
            psi = grasp_psi(b, self.tool)
            tilt = math.radians(rng.uniform(10, 30)) if self.mode == "hand" else 0.0
            R = tool_rotation(psi, tilt)
            centre = b.pose[:3, 3].copy()
            grasp_T = pose(R, centre)
            lift = rng.uniform(0.08, 0.16)
            self.tool = pose(R, centre + np.array([0.0, 0.0, lift]))
            b.held = True
            b.grasp = np.linalg.inv(grasp_T) @ b.pose
            b.grip_extent = extent_along(b.spec, b.pose[:3, :3], R[:, 0])
            self.width = b.grip_extent
        else:
            last = self._by_name[last_place] if last_place else None
            xy = last.pose[:2, 3] if last is not None else HAND_HOME[:2]
            p = np.array([xy[0] + rng.normal(0, 0.03), xy[1] + rng.normal(0, 0.03), rng.uniform(0.12, 0.2)])
            psi = math.pi / 2 + rng.normal(0, 0.3)
            self.tool = pose(tool_rotation(psi, math.radians(20) if self.mode == "hand" else 0.0), p)
            self.width = MAX_WIDTH * 0.8

    # Queries ------------------------------------------------------------------------------------
    def body(self, name: str) -> Body:
        return self._by_name[name]

    @property
    def held(self) -> Body | None:
        for b in self.bodies:
            if b.held:
                return b
        return None

    def camera_model(self, name: str) -> CameraModel:
        try:
            return self._models[name]
        except KeyError:
            raise ValueError(f"unknown camera {name!r}; cameras: {', '.join(self.CAMERAS)}") from None

    def camera_pose(self, name: str) -> np.ndarray:
        """T_world_camera (OpenCV optical frame) of a camera now."""
        if name == "wrist":
            return self.tool @ T_TOOL_WRISTCAM
        if name == "head":
            if self.mode != "hand":
                return self.T_world_ego.copy()
            if self._head_cache is None or self._head_cache[0] != self._version:
                self._head_cache = (self._version, self.head.pose())
            return self._head_cache[1].copy()
        if name == "ego":
            return self.T_world_ego.copy()
        raise ValueError(f"unknown camera {name!r}; cameras: {', '.join(self.CAMERAS)}")

    def head_pose(self) -> np.ndarray:
        return self.camera_pose("head")

    def progress(self) -> float:
        return self.stage / self.task.n_subgoals

    def success(self) -> bool:
        return self.stage >= self.task.n_subgoals

    def termination(self) -> str | None:
        return self._termination

    def current_subgoal(self):
        return None if self.success() else self.task.subgoals[self.stage]

    def state(self) -> WorldState:
        held = self.held
        return WorldState(
            t=self.t, tool_pose=self.tool.copy(), gripper_width=self.width, head_pose=self.head_pose(),
            objects={b.spec.name: b.pose.copy() for b in self.bodies}, held=held.spec.name if held else None,
            stage=self.stage, progress=self.progress(), success=self.success(),
            termination=self._termination, clipped=self._last_clipped)

    # Dynamics -----------------------------------------------------------------------------------
    @staticmethod
    def _check_pose(T: np.ndarray) -> np.ndarray:
        T = np.array(T, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("target tool pose must be a finite 4×4 matrix")
        out = np.eye(4)
        R = T[:3, :3]
        # Already a rotation (the usual case): keep it; otherwise project onto the nearest one (SVD).
        out[:3, :3] = R if np.abs(R.T @ R - np.eye(3)).max() < 1e-9 and np.linalg.det(R) > 0 else _orthonormalise(R)
        out[:3, 3] = T[:3, 3]
        return out

    def set_gaze(self, point: np.ndarray) -> None:
        """Where the person looks (hand mode): the head turns towards it with a lag."""
        self.gaze = np.asarray(point, dtype=float).copy()

    def step(self, target_tool_pose: np.ndarray, gripper_width: float, dt: float) -> WorldState:
        if not (0.0 < dt <= 1.0) or not math.isfinite(dt):
            raise ValueError("dt must be in (0, 1] seconds")
        if not math.isfinite(gripper_width):
            raise ValueError("gripper width must be finite")
        target = self._check_pose(target_tool_pose)
        clipped = False
        if self.mode == "hand":
            new = target
        else:
            new, clipped = self._robot_move(target, dt)
        if new[2, 3] < MIN_TCP_Z:
            new[2, 3] = MIN_TCP_Z
            clipped = clipped or self.mode == "robot"
        self.tool = new
        self._gripper(float(gripper_width), dt)
        self._follow_held()
        self._fall(dt)
        if self.mode == "hand":
            self.head.step(dt, self.gaze, self.tool[:3, 3])
        self.t += dt
        self._update_occluder()
        self._update_progress()
        self._update_termination(dt)
        self._last_clipped = clipped
        self.clipped_steps += int(clipped)
        self._scene = None
        self._version += 1
        return self.state()

    def _robot_move(self, target: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        c = self.config
        clipped = False
        p0, p1 = self.tool[:3, 3], target[:3, 3].copy()
        lo = np.array([r[0] for r in ROBOT_REACH])
        hi = np.array([r[1] for r in ROBOT_REACH])
        pc = np.clip(p1, lo, hi)
        if np.any(pc != p1):
            clipped = True
        d = pc - p0
        n = float(np.linalg.norm(d))
        vmax = c.robot_max_linear * dt
        if n > vmax:
            d *= vmax / n
            clipped = True
        q0 = matrix_to_quat(self.tool[:3, :3])
        q1 = matrix_to_quat(target[:3, :3])
        ang = float(2 * math.acos(min(1.0, abs(float(q0 @ q1)))))
        amax = c.robot_max_angular * dt
        u = 1.0 if ang <= amax else amax / ang
        if u < 1.0:
            clipped = True
        R = quat_to_matrix(slerp(q0, q1, u))
        return pose(R, p0 + d), clipped

    def _gripper(self, cmd: float, dt: float) -> None:
        cmd = float(np.clip(cmd, 0.0, MAX_WIDTH))
        speed = self.config.gripper_speed_hand if self.mode == "hand" else self.config.gripper_speed_robot
        prev = self.width
        step = speed * dt
        new = prev + float(np.clip(cmd - prev, -step, step))
        held = self.held
        if held is not None:
            if cmd > held.grip_extent + self.config.release_margin_m:  # opening: let go
                held.held = False
                held.grasp = None
                self._start_fall(held)
            else:
                new = max(new, held.grip_extent)
        elif new < prev:
            b = self._graspable(prev, new)
            if b is not None:
                b.held = True
                b.grasp = np.linalg.inv(self.tool) @ b.pose
                new = max(new, b.grip_extent)  # the fingers stop at the object, never inside it
        self.width = new

    def _graspable(self, w_prev: float, w_new: float) -> Body | None:
        """The object the closing fingers catch, if any."""
        R = self.tool[:3, :3]
        xt = R[:, 0]
        inv = np.linalg.inv(self.tool)
        best, best_d = None, 1e9
        cos_align = math.cos(math.radians(GRASP_ALIGN_DEG))
        for b in self.bodies:
            if not b.spec.graspable or b.lost or b.held:
                continue
            c = inv[:3, :3] @ b.pose[:3, 3] + inv[:3, 3]
            if abs(c[1]) > GRASP_Y_TOL or not (GRASP_Z_RANGE[0] <= c[2] <= GRASP_Z_RANGE[1]):
                continue
            e = extent_along(b.spec, b.pose[:3, :3], xt)
            if abs(c[0]) + e / 2 > w_prev / 2 + 0.006 or e > MAX_WIDTH:
                continue  # not between the fingers (or a finger would land on it)
            if w_new > e + self.config.grasp_squeeze_m:
                continue  # the pads do not touch it yet
            v = b.pose[:3, :3].T @ xt
            if b.spec.shape == CYLINDER:
                aligned = abs(float(v[0])) <= math.sin(math.radians(GRASP_ALIGN_DEG))
            else:
                aligned = float(np.max(np.abs(v))) >= cos_align
            if not aligned:
                continue  # closing on an edge or a corner: it slips out
            d = float(np.linalg.norm(c))
            if d < best_d:
                best, best_d = b, d
                b.grip_extent = e
        return best

    def _follow_held(self) -> None:
        for b in self.bodies:
            if b.held and b.grasp is not None:
                b.pose = self.tool @ b.grasp

    def _support(self, b: Body) -> tuple[float, bool]:
        """Height of the surface under b's centre, and whether b is off the table (lost)."""
        x, y = b.pose[0, 3], b.pose[1, 3]
        top = None
        for c in self.bodies:
            if c is b or c.spec.shape != CONTAINER:
                continue
            lp = c.pose[:3, :3].T @ (b.pose[:3, 3] - c.pose[:3, 3])
            hx, hy, hz = c.spec.half
            if abs(lp[0]) <= hx and abs(lp[1]) <= hy:
                base = c.pose[2, 3] - hz
                inner = abs(lp[0]) < hx - c.spec.wall and abs(lp[1]) < hy - c.spec.wall
                s = base + (c.spec.wall if inner else 2 * hz)
                top = s if top is None else max(top, s)
        if top is not None:
            return top, False
        on_table = TABLE.x0 <= x <= TABLE.x1 and TABLE.y0 <= y <= TABLE.y1
        return (0.0, False) if on_table else (TABLE.floor_z, True)

    def _start_fall(self, b: Body) -> None:
        # Objects come to rest in their natural pose: a box on a face, a pepper lying on its side.
        R = b.pose[:3, :3]
        z = np.array([0.0, 0.0, 1.0])
        if b.spec.shape == CYLINDER:
            a = R[:, 0]
            h = a - (a @ z) * z
            h = h / np.linalg.norm(h) if np.linalg.norm(h) > 1e-9 else np.array([1.0, 0, 0])
            R = _rotation_between(a, h) @ R
        else:
            k = int(np.argmax(np.abs(R[2, :])))
            axis = R[:, k] * np.sign(R[2, k])
            R = _rotation_between(axis, z) @ R
        b.pose = pose(_orthonormalise(R), b.pose[:3, 3])
        b.falling = True
        b.vz = 0.0

    def _fall(self, dt: float) -> None:
        for b in self.bodies:
            if not b.falling:
                continue
            support, lost = self._support(b)
            rest = support + vertical_extent(b.spec, b.pose[:3, :3])
            b.vz += GRAVITY * dt
            z = b.pose[2, 3] - b.vz * dt
            if z <= rest:
                z = rest
                b.falling = False
                b.vz = 0.0
                b.lost = lost
            b.pose[2, 3] = z

    # Occluder -----------------------------------------------------------------------------------
    def occluding(self) -> bool:
        if not self.task.occluder:
            return False
        c = self.config
        return ((self.t / c.occlusion_period_s + self.occ_phase) % 1.0) < c.occlusion_duty

    def occlusion_target(self) -> Body:
        sg = self.current_subgoal() or self.task.subgoals[-1]
        b = self._by_name[sg.obj]
        return self._by_name[sg.container] if (sg.kind == "place" or b.held) and sg.container else b

    def _update_occluder(self) -> None:
        """During occlusion phases an opaque card sits on the wrist camera's line of sight to the
        target, close to the camera: it hides the target from the wrist view while the egocentric
        camera, looking from elsewhere, sees past it (think of a helper's hand in front of the lens)."""
        self.occluder = None
        if not self.occluding():
            return
        cam = self.camera_pose("wrist")
        tgt = self.occlusion_target()
        c = cam[:3, 3]
        d = tgt.pose[:3, 3] - c
        dist = float(np.linalg.norm(d))
        if dist < 1e-6:
            return
        r = tgt.spec.footprint_radius if tgt.spec.shape != CONTAINER else math.hypot(*tgt.spec.half)
        r = max(r, math.hypot(tgt.spec.half[0], tgt.spec.half[2]))
        s = float(np.clip(0.35 * dist, 0.035, max(0.035, dist - r - 0.01)))
        half = 1.5 * r * s / dist + 0.006
        zc = d / dist
        R = look_at(c, tgt.pose[:3, 3])[:3, :3]  # card normal along the line of sight
        self.occluder = (pose(R, c + zc * s), np.array([half, half, 0.0015]))

    # Progress and termination -------------------------------------------------------------------
    def subgoal_done(self, i: int) -> bool:
        sg = self.task.subgoals[i]
        b = self._by_name[sg.obj]
        if sg.kind == "pick":
            if not b.held:
                return False
            support, _ = self._support(b)
            bottom = b.pose[2, 3] - vertical_extent(b.spec, b.pose[:3, :3])
            return bottom - max(support, 0.0) >= 0.02
        return self.in_container(sg.obj, sg.container)

    def in_container(self, obj: str, container: str) -> bool:
        b, c = self._by_name[obj], self._by_name[container]
        if b.held or b.falling or b.lost:
            return False
        lp = c.pose[:3, :3].T @ (b.pose[:3, 3] - c.pose[:3, 3])
        hx, hy, hz = c.spec.half
        w = c.spec.wall
        return abs(lp[0]) < hx - w and abs(lp[1]) < hy - w and lp[2] < hz + b.spec.half[2] + 0.01

    def _update_progress(self) -> None:
        while self.stage < self.task.n_subgoals and self.subgoal_done(self.stage):
            self.stage += 1

    def _update_termination(self, dt: float) -> None:
        if self._termination is not None:
            return
        if self.success():
            self._termination = "success"
            return
        if any(b.lost for b in self.bodies):
            self._termination = "object_lost"
            return
        p = self.tool[:3, 3]
        inside = all(lo <= v <= hi for v, (lo, hi) in zip(p, WORK_AREA, strict=True))
        self.out_of_area = 0.0 if inside else self.out_of_area + dt
        if self.out_of_area >= self.config.out_of_area_s:
            self._termination = "out_of_workspace"

    # Rendering ----------------------------------------------------------------------------------
    def scene(self) -> Scene:
        if self._scene is not None:
            return self._scene
        kinds, poses, halves, colors, walls, labels = [], [], [], [], [], []

        def add(kind, T, half, color, label, wall=0.0):
            kinds.append(kind)
            poses.append(T)
            halves.append(half)
            colors.append(color)
            labels.append(label)
            walls.append(wall)

        for b in self.bodies:
            s = b.spec
            if s.shape == CUBE:
                add(R_BOX, b.pose, s.half, s.color, b.label)
            elif s.shape == CONTAINER:
                add(R_HOLLOW, b.pose, s.half, s.color, b.label, s.wall)
            else:  # lying cylinder: the renderer's cylinder axis is its local z
                T = b.pose.copy()
                T[:3, :3] = b.pose[:3, :3] @ rot_y(math.pi / 2)
                add(R_CYLINDER, T, (s.half[1], s.half[1], s.half[0]), s.color, b.label)
        T = self.tool
        R = T[:3, :3]
        g = 50
        for sgn in (-1.0, 1.0):
            off = np.array([sgn * (self.width / 2 + FINGER_HALF[0]), 0.0, FINGER_Z])
            add(R_BOX, pose(R, T[:3, 3] + R @ off), FINGER_HALF, (48, 48, 52), g)
        add(R_BOX, pose(R, T[:3, 3] + R @ np.array([0, 0, PALM_Z])), PALM_HALF, (96, 98, 108), g)
        if self.mode == "hand":
            hand = T[:3, 3] + R @ np.array([0, 0.0, -0.13])
            add(R_BOX, pose(R, hand), (0.022, 0.036, 0.04), (222, 178, 150), g)
            # The forearm runs from the hand back towards the demonstrator's right shoulder.
            shoulder = self.head.stance + np.array([0.05, -0.17, -0.22])
            d = shoulder - hand
            n = float(np.linalg.norm(d))
            if n > 0.05:
                Rf = look_at(hand, shoulder)[:3, :3]
                add(R_CYLINDER, pose(Rf, hand + d / n * 0.16), (0.032, 0.032, 0.12), (70, 90, 150), g)
        else:
            add(R_CYLINDER, pose(R, T[:3, 3] + R @ np.array([0, 0.0, -0.11])), (0.035, 0.035, 0.03),
                (200, 200, 205), g)
            add(R_CYLINDER, pose(R, T[:3, 3] + R @ np.array([0, 0.0, -0.29])), (0.045, 0.045, 0.15),
                (225, 228, 232), g)
        if self.occluder is not None:
            add(R_BOX, self.occluder[0], self.occluder[1], (85, 85, 95), 60)
        self._scene = Scene(np.array(kinds), np.array(poses), np.array(halves, dtype=float),
                            np.array(colors, dtype=float), np.array(walls), np.array(labels), table=TABLE)
        return self._scene

    def renderer(self, camera: str, size: int | tuple[int, int]) -> Renderer:
        w, h = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        key = (camera, w, h)
        r = self._renderers.get(key)
        if r is None:
            model = self.camera_model(camera)
            r = Renderer(model if (model.width, model.height) == (w, h) else model.resized(w, h))
            self._renderers[key] = r
        return r

    def render(self, camera: str = "wrist", size: int | tuple[int, int] = 96) -> np.ndarray:
        """RGB uint8 (H, W, 3) image of ``camera`` at ``size`` (int: square, or (width, height))."""
        return self.renderer(camera, size).render(self.camera_pose(camera), self.scene())

    def render_frame(self, camera: str = "wrist", size: int | tuple[int, int] = 96, labels: bool = True,
                     depth: bool = False) -> Frame:
        return self.renderer(camera, size).render_frame(self.camera_pose(camera), self.scene(),
                                                        labels=labels, depth=depth)

    def label_of(self, name: str) -> int:
        if name == "gripper":
            return 50
        if name == "occluder":
            return 60
        return self._by_name[name].label

    def observe(self, size: int | tuple[int, int] | None = 96, cameras: tuple[str, ...] = ("wrist", "head")
                ) -> dict:
        """One observation o = {I^W, I^H, T^W, T^H, g} (the paper's §3.1) plus task bookkeeping.
        ``size=None`` skips the images."""
        obs = {
            "t": self.t, "task": self.task.name, "wrist_pose": self.tool.copy(), "head_pose": self.head_pose(),
            "gripper_width": self.width, "progress": self.progress(), "stage": self.stage,
            "success": self.success(), "partial": self.partial,
        }
        if size is not None:
            for cam in cameras:
                obs[f"{cam}_image"] = self.render(cam, size)
        return obs

    # Render state (the sim devices: one process simulates, others render what it sees) ----------
    def render_state(self) -> dict:
        """Everything a camera needs to draw this moment, as plain lists (msgpack/JSON-able)."""
        occ = None
        if self.occluder is not None:
            occ = [float(v) for v in self.occluder[0].ravel()] + [float(v) for v in self.occluder[1]]
        return {
            "task": self.task.name, "mode": self.mode, "t": float(self.t),
            "tool": [float(v) for v in self.tool.ravel()], "width": float(self.width),
            "head": [float(v) for v in self.head_pose().ravel()],
            "ego": [float(v) for v in self.T_world_ego.ravel()],
            "bodies": [[float(v) for v in b.pose.ravel()] for b in self.bodies],
            "occluder": occ, "stage": int(self.stage), "partial": bool(self.partial),
            "held": next((i for i, b in enumerate(self.bodies) if b.held), -1),
        }

    def apply_render_state(self, d: dict) -> None:
        """Show the moment ``render_state`` described (same task and mode). Raises ValueError on
        anything malformed, leaving the world as it was."""

        def mat(v, n=16) -> np.ndarray:
            if not isinstance(v, list | tuple) or len(v) != n:
                raise ValueError(f"expected {n} numbers")
            a = np.array(v, dtype=float)
            if not np.all(np.isfinite(a)):
                raise ValueError("non-finite value")
            return a

        if d.get("task") != self.task.name or d.get("mode") != self.mode:
            raise ValueError(f"state is for task {d.get('task')!r} in mode {d.get('mode')!r}, "
                             f"this world is {self.task.name!r} in {self.mode!r}")
        bodies = d.get("bodies")
        if not isinstance(bodies, list) or len(bodies) != len(self.bodies):
            raise ValueError(f"expected {len(self.bodies)} bodies")
        tool = self._check_pose(mat(d.get("tool")).reshape(4, 4))
        head = self._check_pose(mat(d.get("head")).reshape(4, 4))
        ego = self._check_pose(mat(d.get("ego")).reshape(4, 4))
        poses = [self._check_pose(mat(b).reshape(4, 4)) for b in bodies]
        width = float(d.get("width", 0.0))
        t = float(d.get("t", 0.0))
        if not (math.isfinite(width) and math.isfinite(t)):
            raise ValueError("non-finite width or time")
        occ = d.get("occluder")
        occluder = None
        if occ is not None:
            a = mat(occ, 19)
            occluder = (self._check_pose(a[:16].reshape(4, 4)), np.abs(a[16:]))
        held = int(d.get("held", -1))
        self.tool, self.width, self.t, self.T_world_ego = tool, float(np.clip(width, 0, MAX_WIDTH)), t, ego
        for i, (b, T) in enumerate(zip(self.bodies, poses, strict=True)):
            b.pose = T
            b.held = i == held
        self.occluder = occluder
        self.stage = int(np.clip(int(d.get("stage", 0)), 0, self.task.n_subgoals))
        self.partial = bool(d.get("partial", False))
        self._version += 1
        self._head_cache = (self._version, head)
        self._scene = None

    # Snapshots (the guided demonstrator tries candidate starts and comes back) -------------------
    def snapshot(self) -> dict:
        keep = ("seed", "layout", "t", "bodies", "tool", "width", "stage", "partial", "start_stage",
                "gaze", "head", "occ_phase", "occluder", "out_of_area", "_termination", "clipped_steps",
                "_last_clipped", "rng")
        return copy.deepcopy({k: getattr(self, k) for k in keep})

    def restore(self, snap: dict) -> None:
        for k, v in copy.deepcopy(snap).items():
            setattr(self, k, v)
        self._by_name = {b.spec.name: b for b in self.bodies}
        self._scene = None
        self._version += 1


def grasp_psi(b: Body, tool: np.ndarray, prefer: float = math.pi / 2) -> float:
    """The closing direction (world yaw) for grasping b: across a pair of faces of a box, across the
    diameter of a lying cylinder; of the symmetric choices, the one nearest the comfortable ``prefer``
    and the tool's current yaw."""
    R = b.pose[:3, :3]
    if b.spec.shape == CYLINDER:
        a = R[:, 0]
        base = math.atan2(a[1], a[0]) + math.pi / 2
        options = [base + k * math.pi for k in range(2)]
    else:
        base = math.atan2(R[1, 0], R[0, 0])
        options = [base + k * math.pi / 2 for k in range(4)]
    cur = tool_angles(tool[:3, :3])[0]
    return min((wrap(o) for o in options), key=lambda o: abs(wrap(o - prefer)) + 0.5 * abs(wrap(o - cur)))
