"""The simulated tabletop tasks, modelled on the paper's appendix (Task Details) and its subgoals.

World frame (shared by every pose in the simulation): origin at the robot base / the front edge of
the table where the demonstrator stands, x away from the demonstrator, y to their left, z up; the
table top is the plane z = 0. All lengths in metres, angles in radians.

Tasks and their subgoals (task progress score, TPS):
- ``pick_cube``: pick up the yellow cube (50 %), put it in the box (100 %). Appendix: cube and box in a
  region of about 30 cm × 30 cm, cube yaw within 45° (we read this as uniform in [-45°, +45°], which
  for a cube covers every distinct yaw); the box yaw is not given: we use ±15°.
- ``sort`` (the appendix's Pepper Sorting): pick the green pepper (25 %), put it in the green tray
  (50 %), pick the chili (75 %), put it in the red tray (100 %). Appendix: the two peppers and the two
  trays independently in about 40 cm × 40 cm, yaw randomised (we use the full circle). The peppers are
  lying cylinders (green: Ø 5.6 cm × 8 cm; chili: Ø 2.2 cm × 11 cm).
- ``occluded``: ``pick_cube``'s objects, ranges and subgoals, plus an occluder that, during regular
  occlusion phases (period 3 s, half of it occluded, random phase per layout), hides the current
  target (the cube, then the box) from the wrist camera while the egocentric camera still sees it.

Placements are rejection-sampled so that footprints (bounding circles plus 1 cm) never overlap, as
the appendix requires ("avoiding initial object overlap"); a seed reproduces a layout exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# Object shapes.
CUBE, CYLINDER, CONTAINER = "box", "cylinder", "container"


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    shape: str  # CUBE (solid box), CYLINDER (lying: axis along the object's local x), CONTAINER
    half: tuple[float, float, float]  # box/container half extents; cylinder: (half length, r, r)
    color: tuple[int, int, int]
    graspable: bool = True
    wall: float = 0.0  # container wall and floor thickness
    yaw_range: tuple[float, float] = (-math.pi, math.pi)
    yaw_symmetry: float = 2 * math.pi  # the object looks the same after this yaw rotation

    @property
    def footprint_radius(self) -> float:
        return math.hypot(self.half[0], self.half[1])

    @property
    def rest_height(self) -> float:
        """Height of the centre above the supporting surface when resting."""
        return self.half[2]


@dataclass(frozen=True)
class Subgoal:
    kind: str  # "pick" or "place"
    obj: str
    container: str = ""

    def label(self) -> str:
        return f"pick {self.obj}" if self.kind == "pick" else f"put {self.obj} in {self.container}"


@dataclass(frozen=True)
class TaskSpec:
    name: str
    objects: tuple[ObjectSpec, ...]
    subgoals: tuple[Subgoal, ...]
    region_center: tuple[float, float]
    region_size: tuple[float, float]  # (x extent, y extent) of the placement region
    occluder: bool = False
    description: str = ""
    yaw_overrides: dict[str, tuple[float, float]] = field(default_factory=dict)

    def obj(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(name)

    @property
    def region(self) -> tuple[float, float, float, float]:
        cx, cy = self.region_center
        sx, sy = self.region_size
        return (cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2)

    @property
    def n_subgoals(self) -> int:
        return len(self.subgoals)

    def progress_levels(self) -> list[float]:
        """The TPS after each subgoal, e.g. [0.5, 1.0] for pick_cube."""
        n = self.n_subgoals
        return [(i + 1) / n for i in range(n)]


_D = math.radians
_CUBE = ObjectSpec("cube", CUBE, (0.02, 0.02, 0.02), (236, 200, 40), yaw_range=(-_D(45), _D(45)),
                   yaw_symmetry=math.pi / 2)
_BOX = ObjectSpec("box", CONTAINER, (0.07, 0.07, 0.03), (60, 110, 190), graspable=False, wall=0.006,
                  yaw_range=(-_D(15), _D(15)), yaw_symmetry=math.pi / 2)
_GREEN = ObjectSpec("green_pepper", CYLINDER, (0.04, 0.028, 0.028), (70, 160, 60), yaw_symmetry=math.pi)
_CHILI = ObjectSpec("chili", CYLINDER, (0.055, 0.011, 0.011), (210, 40, 35), yaw_symmetry=math.pi)
_GTRAY = ObjectSpec("green_tray", CONTAINER, (0.085, 0.06, 0.015), (110, 190, 110), graspable=False,
                    wall=0.005, yaw_symmetry=math.pi)
_RTRAY = ObjectSpec("red_tray", CONTAINER, (0.085, 0.06, 0.015), (200, 100, 100), graspable=False,
                    wall=0.005, yaw_symmetry=math.pi)

TASKS: dict[str, TaskSpec] = {
    "pick_cube": TaskSpec(
        "pick_cube", (_CUBE, _BOX),
        (Subgoal("pick", "cube"), Subgoal("place", "cube", "box")),
        region_center=(0.45, 0.0), region_size=(0.30, 0.30),
        description="pick up the yellow cube (50 %) and put it in the box (100 %)"),
    "sort": TaskSpec(
        "sort", (_GREEN, _CHILI, _GTRAY, _RTRAY),
        (Subgoal("pick", "green_pepper"), Subgoal("place", "green_pepper", "green_tray"),
         Subgoal("pick", "chili"), Subgoal("place", "chili", "red_tray")),
        region_center=(0.45, 0.0), region_size=(0.40, 0.40),
        description="green pepper into the green tray, then the chili into the red tray (25/50/75/100 %)"),
    "occluded": TaskSpec(
        "occluded", (_CUBE, _BOX),
        (Subgoal("pick", "cube"), Subgoal("place", "cube", "box")),
        region_center=(0.45, 0.0), region_size=(0.30, 0.30), occluder=True,
        description="pick_cube while an occluder regularly hides the target from the wrist camera"),
}


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}") from None


Layout = dict[str, tuple[float, float, float]]  # object name -> (x, y, yaw)


def layout_ok(task: TaskSpec, layout: Layout, margin: float = 0.01) -> bool:
    """True when every object is inside the region and no two footprints overlap."""
    x0, x1, y0, y1 = task.region
    names = [o.name for o in task.objects]
    for n in names:
        if n not in layout:
            return False
        x, y, _ = layout[n]
        if not (x0 - 1e-9 <= x <= x1 + 1e-9 and y0 - 1e-9 <= y <= y1 + 1e-9):
            return False
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ra, rb = task.obj(a).footprint_radius, task.obj(b).footprint_radius
            (xa, ya, _), (xb, yb, _) = layout[a], layout[b]
            if math.hypot(xa - xb, ya - yb) < ra + rb + margin:
                return False
    return True


def sample_layout(task: TaskSpec, rng: np.random.Generator, center: Layout | None = None,
                  sigma_xy: float | None = None, sigma_yaw: float | None = None,
                  max_tries: int = 2000) -> Layout:
    """A random non-overlapping layout within the task's ranges.

    With ``center`` and sigmas, positions/yaws are drawn around ``center`` (a habitual arrangement,
    still clipped to the ranges); otherwise uniformly over the ranges."""
    x0, x1, y0, y1 = task.region
    for _ in range(max_tries):
        out: Layout = {}
        for o in task.objects:
            lo, hi = o.yaw_range
            if center is not None and sigma_xy is not None:
                cx, cy, cyaw = center[o.name]
                x = float(np.clip(cx + rng.normal(0, sigma_xy), x0, x1))
                y = float(np.clip(cy + rng.normal(0, sigma_xy), y0, y1))
                yaw = cyaw + rng.normal(0, sigma_yaw or 0.0)
                if hi - lo < 2 * math.pi - 1e-9:
                    yaw = float(np.clip(yaw, lo, hi))
                else:
                    yaw = float((yaw + math.pi) % (2 * math.pi) - math.pi)
            else:
                x = float(rng.uniform(x0, x1))
                y = float(rng.uniform(y0, y1))
                yaw = float(rng.uniform(lo, hi))
            out[o.name] = (x, y, yaw)
        if layout_ok(task, out):
            return out
    raise RuntimeError(f"could not place the objects of {task.name} without overlap")
